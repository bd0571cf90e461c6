"""Holds requirements.lock to pyproject.toml and to the rules a lock for this project keeps.

Run by `make install` before anything is installed from the lock, and by `make lock` after a
re-resolve; the tests call the same functions. Only the standard library and `packaging` (pinned in
the lock, installed first by the Makefile's bootstrap) are used.

    python tools/lockcheck.py [--pyproject pyproject.toml] [--lock requirements.lock]
    python tools/lockcheck.py --pins NAME...   # print NAME==VERSION for each, from the lock

Exit status 1, with every problem on stderr, when the lock and pyproject.toml disagree or the lock
breaks a rule:
- every requirement in [project.dependencies] and the `dev` extra is pinned, at a version its
  range admits (markers are evaluated for this interpreter);
- every pin the lock says came from pyproject.toml is still asked for there (a dependency removed
  from pyproject.toml leaves no stale pin);
- no machine path (`file:`, an absolute path, or an index/find-links option) is written in it;
- no `nvidia-*` package (the CUDA build of torch pulled them), and torch is the `+cpu` build;
- setuptools is pinned (torch needs a recent one, and an unpinned one drifts).
"""

from __future__ import annotations

import argparse
import re
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXTRA = "dev"
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
_OWN = "polishcell (pyproject.toml)"


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@dataclass
class Lock:
    pins: dict[str, str] = field(default_factory=dict)  # canonical name -> version
    via: dict[str, list[str]] = field(default_factory=dict)  # canonical name -> what asked for it
    lines: list[str] = field(default_factory=list)


def parse_lock(text: str) -> Lock:
    """Pins and their `# via` annotations, as pip-compile writes them."""
    lock = Lock(lines=text.splitlines())
    current: str | None = None
    for raw in lock.lines:
        line = raw.strip()
        m = _PIN.match(line)
        if m:
            current = canonical(m.group(1))
            lock.pins[current] = m.group(2)
            lock.via[current] = []
            continue
        if current is None or not line.startswith("#"):
            if line and not line.startswith("#"):
                current = None
            continue
        body = line.lstrip("#").strip()
        if body.startswith("via"):
            body = body[3:].strip()
        if body and not body.startswith("The following packages"):
            lock.via[current].append(body)
    return lock


def requirements(pyproject: dict) -> list[str]:
    project = pyproject["project"]
    return list(project.get("dependencies", [])) + list(
        project.get("optional-dependencies", {}).get(EXTRA, [])
    )


def check(pyproject_text: str, lock_text: str) -> list[str]:
    """Every problem found, as a sentence; an empty list when the lock is right."""
    from packaging.requirements import Requirement
    from packaging.version import Version

    problems: list[str] = []
    lock = parse_lock(lock_text)
    if not lock.pins:
        return ["the lock pins nothing"]
    asked: set[str] = set()
    for spec in requirements(tomllib.loads(pyproject_text)):
        req = Requirement(spec)
        if req.marker is not None and not req.marker.evaluate({"extra": EXTRA}):
            continue
        name = canonical(req.name)
        asked.add(name)
        pinned = lock.pins.get(name)
        if pinned is None:
            problems.append(f"{req.name}: asked for in pyproject.toml ({spec}) but not in the lock")
        elif not req.specifier.contains(Version(pinned), prereleases=True):
            problems.append(
                f"{req.name}: the lock pins {pinned}, outside pyproject.toml's range {spec!r}"
            )
    for name, vias in lock.via.items():
        if vias and all(v == _OWN for v in vias) and name not in asked:
            problems.append(
                f"{name}: pinned in the lock for pyproject.toml, which no longer asks for it"
            )
    for number, raw in enumerate(lock.lines, 1):
        line = raw.strip()
        if re.search(r"\bfile:/|(^|[\s=])/(opt|home|root|tmp|usr|work|mnt|srv)/", line) or re.match(
            r"^-(f|i)\b|^--(find-links|index-url|extra-index-url|trusted-host)", line
        ):
            problems.append(f"line {number}: a machine path or index option: {line}")
    nvidia = sorted(n for n in lock.pins if n.startswith("nvidia-"))
    if nvidia:
        problems.append(f"CUDA packages in the lock (the CUDA torch was resolved): {nvidia}")
    torch = lock.pins.get("torch")
    if torch is None or not torch.endswith("+cpu"):
        problems.append(f"torch must be the CPU build (+cpu); the lock pins {torch}")
    if "setuptools" not in lock.pins:
        problems.append("setuptools is not pinned (lock with pip-compile --allow-unsafe)")
    return problems


def pins(lock_text: str, names: list[str]) -> list[str]:
    lock = parse_lock(lock_text)
    missing = [n for n in names if canonical(n) not in lock.pins]
    if missing:
        raise SystemExit(f"lockcheck: not in the lock: {missing}")
    return [f"{n}=={lock.pins[canonical(n)]}" for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pyproject", type=Path, default=ROOT / "pyproject.toml")
    ap.add_argument("--lock", type=Path, default=ROOT / "requirements.lock")
    ap.add_argument("--pins", nargs="+", metavar="NAME", help="print these packages' pins")
    args = ap.parse_args(argv)
    lock_text = args.lock.read_text()
    if args.pins:
        print(" ".join(pins(lock_text, args.pins)))
        return 0
    problems = check(args.pyproject.read_text(), lock_text)
    if problems:
        print(f"lockcheck: {args.lock.name} and {args.pyproject.name} disagree:", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        print("  run `make lock` to re-resolve, then the full suite (`make test`)", file=sys.stderr)
        return 1
    count = len(parse_lock(lock_text).pins)
    print(f"lockcheck: {args.lock.name} agrees with {args.pyproject.name} ({count} pins)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
