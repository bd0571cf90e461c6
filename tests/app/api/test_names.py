"""Names of surfaces and operators: printable, at most 64 characters, no path separators, not "."
or ".." (nor blank): anything else is a 422 that says which rule it breaks, and nothing is made
or changed. The published schema says the same rule the server applies."""

from __future__ import annotations

from typing import Any

import jsonschema_rs
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter, ValidationError

from app.api.schemas import NAME_PATTERN, Name, OperatorLabel, SurfaceName
from tests.app.waits import STOPPED

SURFACE = {"friction_mean": 0.3, "ink_removal_per_pa": 1e-10}
BLANK_OR_DOTS = "a name needs a character other than spaces and dots"
SEPARATOR = "a name holds no path separator"
# (name, what the 422 says)
BAD = [
    ("..", BLANK_OR_DOTS),
    (".", BLANK_OR_DOTS),
    ("   ", BLANK_OR_DOTS),
    ("a/b", SEPARATOR),
    ("a\\b", SEPARATOR),
    ("\x00x", "a name holds no control or invisible characters (got U+0000)"),
    ("\u202eevil", "a name holds no control or invisible characters (got U+202E)"),
    ("x" * 65, "a name is at most 64 characters, got 65"),
]


def _refused(r: Any, field: str, says: str) -> None:
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"][-1] == field and says in error["msg"], error


@pytest.mark.parametrize(("name", "says"), [*BAD, ("", BLANK_OR_DOTS)])
def test_a_bad_surface_name_is_refused_and_nothing_is_made_or_renamed(
    server, name: str, says: str
) -> None:
    client, keys, _ = server
    eng = keys["engineer"]
    before = client.get("/api/v1/surfaces", headers=eng).json()
    _refused(
        client.post("/api/v1/surfaces", json={"name": name, **SURFACE}, headers=eng), "name", says
    )
    first = before[0]
    r = client.patch(f"/api/v1/surfaces/{first['id']}", json={"name": name}, headers=eng)
    _refused(r, "name", says)
    assert client.get("/api/v1/surfaces", headers=eng).json() == before


def test_good_names_still_work(server) -> None:
    client, keys, _ = server
    eng, op = keys["engineer"], keys["operator"]
    r = client.post("/api/v1/surfaces", json={"name": "glass-2.v1", **SURFACE}, headers=eng)
    assert r.status_code == 201 and r.json()["name"] == "glass-2.v1", r.text
    r = client.patch(f"/api/v1/surfaces/{r.json()['id']}", json={"name": "x" * 64}, headers=eng)
    assert r.status_code == 200 and r.json()["name"] == "x" * 64, r.text
    # A surface name is part of URLs: letters, digits, "_", "." and "-" only.
    body = {"name": "glass panel", **SURFACE}
    _refused(client.post("/api/v1/surfaces", json=body, headers=eng), "name", "a surface name is")
    # An operator's label may be any printable name, or none.
    body = {"surface": "whiteboard", "operator_label": "Ç. Öperatör (night shift)"}
    run = client.post("/api/v1/demonstrations", json=body, headers=op)
    assert run.status_code == 201 and run.json()["operator_label"] == body["operator_label"]
    run_id = run.json()["id"]
    assert client.post(f"/api/v1/runs/{run_id}/stop", headers=op).status_code in STOPPED
    r = client.patch(f"/api/v1/runs/{run_id}", json={"operator_label": ""}, headers=op)
    assert r.status_code == 200 and r.json()["operator_label"] == ""


@pytest.mark.parametrize(("name", "says"), BAD)
def test_a_bad_operator_label_starts_nothing_and_changes_nothing(
    server, name: str, says: str
) -> None:
    client, keys, _ = server
    op = keys["operator"]
    body = {"surface": "whiteboard", "operator_label": name}
    _refused(client.post("/api/v1/demonstrations", json=body, headers=op), "operator_label", says)
    assert client.get("/api/v1/cell", headers=op).json()["active_run"] is None
    body = {"surface": "whiteboard", "operator_label": "A. Operator"}
    run = client.post("/api/v1/demonstrations", json=body, headers=op).json()
    assert client.post(f"/api/v1/runs/{run['id']}/stop", headers=op).status_code in STOPPED
    r = client.patch(f"/api/v1/runs/{run['id']}", json={"operator_label": name}, headers=op)
    _refused(r, "operator_label", says)
    got = client.get(f"/api/v1/runs/{run['id']}", headers=op).json()
    assert got["operator_label"] == "A. Operator"


@pytest.mark.parametrize("order_id", ["..", ".", "a/b", "WO/7"])
def test_a_work_order_id_its_url_cannot_name_is_refused(server, order_id: str) -> None:
    client, keys, _ = server
    op = keys["operator"]
    body = {"order_id": order_id, "surface": "whiteboard", "cycles": 1}
    r = client.post("/api/v1/work-orders", json=body, headers=op)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "order_id", r.text
    assert client.get("/api/v1/work-orders", headers=op).json() == []
    body["order_id"] = "WO:7.a"
    assert client.post("/api/v1/work-orders", json=body, headers=op).status_code == 201


ADAPTERS = {"name": Name, "label": OperatorLabel, "surface": SurfaceName}


@pytest.mark.parametrize("kind", list(ADAPTERS))
def test_the_published_schema_says_exactly_what_the_server_takes(kind: str) -> None:
    adapter: TypeAdapter[str] = TypeAdapter(ADAPTERS[kind])
    schema = jsonschema_rs.validator_for(adapter.json_schema())  # as clients and fuzzers read it
    specials = st.sampled_from(["", ".", "..", "...", " a", "a\n", "a\u3000", "\u3000", "é", "a b"])

    @settings(max_examples=400, deadline=None)
    @given(st.one_of(st.text(max_size=70), st.from_regex(NAME_PATTERN), specials))
    def agree(value: str) -> None:
        try:
            adapter.validate_python(value)
            taken = True
        except ValidationError:
            taken = False
        assert taken == schema.is_valid(value), (value, taken)

    agree()
