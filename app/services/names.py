"""Names people type: of surfaces, operators, people and systems holding keys, stations.

One rule for the API's schemas (`app.api.schemas.Name`) and the command line.
"""

from __future__ import annotations

import re

# A name (a surface's, an operator's) is shown in the console, the runs table and the audit log,
# and a client may well make a file or a folder of it: it must read as what it is, and never be
# a path. Not in a name:
# control characters (C0, DEL, C1), the line and paragraph separators, the invisible characters
# that hide or reorder text (zero-width, bidirectional overrides), and "/" or "\". It needs one
# character other than blanks and dots, so "", "  ", "." and ".." are no names.
NAME_MAX = 64
_UNSHOWN = r"\x00-\x1f\x7f-\x9f\u200b-\u200f\u2028-\u202e\u2060-\u2064\u2066-\u2069\ufeff"
_BLANK = r" \u00a0\u1680\u2000-\u200a\u202f\u205f\u3000"
_NAME_CHAR = rf"[^{_UNSHOWN}/\\]"
_NAME_BODY = rf"{_NAME_CHAR}*[^{_UNSHOWN}/\\{_BLANK}.]{_NAME_CHAR}*"
# The JSON Schema says the rule as the validators apply it (no \s: regex dialects differ on it).
NAME_PATTERN = rf"^{_NAME_BODY}$"
LABEL_PATTERN = rf"^(?:{_NAME_BODY})?$"
SURFACE_PATTERN = r"^[A-Za-z0-9_.-]*[A-Za-z0-9_-][A-Za-z0-9_.-]*$"
_UNSHOWN_CHAR = re.compile(rf"[{_UNSHOWN}]")


def check_name(value: str) -> str:
    """A name by the rules above, or a ValueError that says which it breaks."""
    if len(value) > NAME_MAX:
        raise ValueError(f"a name is at most {NAME_MAX} characters, got {len(value)}")
    if re.fullmatch(NAME_PATTERN, value):
        return value
    if "/" in value or "\\" in value:
        raise ValueError("a name holds no path separator ('/' or '\\')")
    unshown = _UNSHOWN_CHAR.search(value)
    if unshown is not None:
        code = f"U+{ord(unshown.group()):04X}"
        raise ValueError(f"a name holds no control or invisible characters (got {code})")
    raise ValueError("a name needs a character other than spaces and dots ('.' and '..' are none)")
