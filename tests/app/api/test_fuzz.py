"""schemathesis against the running server: no 5xx, every response matches its declared schema;
data the schema admits is accepted and data it refuses is refused (both generation modes)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.app.live import live_server as live


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    # No local station on loopback: schemathesis's ignored_auth check expects every guarded
    # route refused without the key, and at a station the STOP needs no sign-in. Wrong keys
    # are held only briefly: the fuzzer signs in with random keys in sequence.
    settings = {
        "local_stations": ["192.0.2.1"],  # TEST-NET: a setting only, nothing is sent there
        "auth_delay_s": 0.001,
        "auth_delay_max_s": 0.01,
    }
    with live(Path(tmp_path_factory.mktemp("fuzz")), **settings) as (base, keys):
        yield base, keys["admin"]


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_api_never_fails_and_keeps_its_schema(
    live_server: tuple[str, str], mode: GenerationMode
) -> None:
    base, key = live_server
    schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
    failures: list[str] = []
    no_input: list[str] = []
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        n_ops += 1

        @settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(generation_mode=mode))
        def run(case) -> None:  # type: ignore[no-untyped-def]
            # No checks named and none excluded: every check schemathesis 4 enables by default
            # runs, which is all of its built-in ones (among them ignored_auth, which sends the
            # case again without the key and expects it refused; positive_data_acceptance and
            # negative_data_rejection, which hold the server to the schema both ways).
            case.call_and_validate(headers={"X-API-Key": key})

        try:
            run()
        except Unsatisfiable:
            if mode is GenerationMode.NEGATIVE:
                no_input.append(op.path)  # takes nothing that could be made invalid
                continue
            failures.append(f"{op.method.upper()} {op.path}: no case could be generated")
        except BaseException as exc:  # collect every operation's failure, then report them all
            subs = getattr(exc, "exceptions", [exc])
            text = " | ".join(str(e)[:400] for e in subs[:3])
            failures.append(f"{op.method.upper()} {op.path}: {text}")
    assert n_ops >= 30
    assert n_ops - len(no_input) >= 30, no_input  # most operations take input to get wrong
    assert not failures, "\n\n".join(failures)
