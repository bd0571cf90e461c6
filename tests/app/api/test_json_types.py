"""Request bodies take JSON's types as the published schema gives them: a boolean or a string where
a number or an integer is declared, or a number where a boolean is, is a 422 naming the field, and
nothing is created or injected (pydantic's lax mode took all of them)."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import TypeAdapter, ValidationError

from sim.faults import FaultRequest

SURFACE = {"name": "glass", "friction_mean": 0.3, "ink_removal_per_pa": 1e-10}

CASES: list[tuple[str, str, dict[str, Any], list[str | int]]] = [
    ("post", "/api/v1/surfaces", {**SURFACE, "friction_seed": False}, ["friction_seed"]),
    ("post", "/api/v1/surfaces", {**SURFACE, "friction_mean": "0.3"}, ["friction_mean"]),
    ("post", "/api/v1/usecase-reports", {"quick": True, "seed": False}, ["seed"]),
    ("post", "/api/v1/usecase-reports", {"quick": 1}, ["quick"]),
    (
        "post",
        "/api/v1/sim/faults",
        {"fault": "control_error", "after_s": False},
        ["control_error", "after_s"],
    ),
    (
        "post",
        "/api/v1/sim/faults",
        {"fault": "yank", "direction": [True, 0, 0]},
        ["yank", "direction", 0],
    ),
    (
        "patch",
        "/api/v1/controller/params",
        {"mass_kg": [3, 3, True], "damping_n_s_per_m": [100, 100, 400]},
        ["mass_kg", 2],
    ),
    ("post", "/api/v1/sim/human-force", {"force": [0, 0, "-5"], "duration_s": 1}, ["force", 2]),
]


@pytest.mark.parametrize(("method", "url", "body", "loc"), CASES)
def test_a_wrong_json_type_is_a_422_naming_the_field(
    server, method: str, url: str, body: dict[str, Any], loc: list[str | int]
) -> None:
    client, keys, _ = server
    before = client.get("/api/v1/surfaces", headers=keys["viewer"]).json()
    r = client.request(method.upper(), url, json=body, headers=keys["admin"])
    assert r.status_code == 422, r.text
    assert any(e["loc"] == ["body", *loc] for e in r.json()["detail"]), r.json()
    assert client.get("/api/v1/surfaces", headers=keys["viewer"]).json() == before
    assert client.get("/api/v1/sim/faults", headers=keys["viewer"]).json()["faults"] == []


def test_integers_serve_as_numbers_and_whole_numbers_as_integers(server) -> None:
    """As in JSON Schema: 1 is a number, and 40335.0 an integer (40335.5 is not)."""
    client, keys, _ = server
    r = client.post("/api/v1/surfaces", json={**SURFACE, "friction_mean": 1}, headers=keys["admin"])
    assert r.status_code == 201 and r.json()["friction_mean"] == 1.0, r.text
    body = {**SURFACE, "name": "tz", "friction_seed": 40335.0}
    r = client.post("/api/v1/surfaces", json=body, headers=keys["admin"])
    assert r.status_code == 201 and r.json()["friction_seed"] == 40335, r.text
    body = {**SURFACE, "name": "tz2", "friction_seed": 40335.5}
    r = client.post("/api/v1/surfaces", json=body, headers=keys["admin"])
    assert r.status_code == 422 and "fractional part" in r.text, r.text


def test_fault_specs_built_in_code_follow_the_same_rule() -> None:
    faults = TypeAdapter(FaultRequest)
    spikes = faults.validate_python({"fault": "spikes", "sensor": "handle", "magnitude_n": 60})
    assert spikes.magnitude_n == 60.0  # type: ignore[union-attr]
    for bad in ({"magnitude_n": True}, {"magnitude_n": "60"}, {"interval_s": False}):
        with pytest.raises(ValidationError):
            faults.validate_python({"fault": "spikes", "sensor": "handle", "magnitude_n": 1, **bad})
