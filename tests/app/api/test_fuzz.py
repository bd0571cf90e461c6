"""schemathesis against the running server: no 5xx, every response matches its declared schema."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from tests.app.live import live_server as live


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    with live(Path(tmp_path_factory.mktemp("fuzz"))) as (base, keys):
        yield base, keys["admin"]


def test_api_never_fails_and_keeps_its_schema(live_server: tuple[str, str]) -> None:
    base, key = live_server
    schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
    failures: list[str] = []
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        n_ops += 1

        @settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def run(case) -> None:  # type: ignore[no-untyped-def]
            # No checks named and none excluded: every check schemathesis 4 enables by default
            # runs, which is all of its built-in ones (among them ignored_auth, which sends the
            # case again without the key and expects it refused).
            case.call_and_validate(headers={"X-API-Key": key})

        try:
            run()
        except BaseException as exc:  # collect every operation's failure, then report them all
            subs = getattr(exc, "exceptions", [exc])
            text = " | ".join(str(e)[:400] for e in subs[:3])
            failures.append(f"{op.method.upper()} {op.path}: {text}")
    assert n_ops >= 30
    assert not failures, "\n\n".join(failures)
