"""A method a path lacks gets a 405 whose `Allow` lists exactly the methods the OpenAPI document
gives that path; a path no route has gets a 404; everything outside /api/ is the console's."""

from __future__ import annotations

import re
from typing import Any

METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


def _concrete(path: str, doc: dict[str, Any]) -> str:
    """The path with each parameter filled by a value of its declared type."""
    params = {
        p["name"]: p["schema"]
        for op in doc["paths"][path].values()
        for p in op.get("parameters", [])
        if p["in"] == "path"
    }

    def value(m: re.Match[str]) -> str:
        schema = params[m.group(1)]
        return "7" if schema.get("type") == "integer" else "whiteboard"

    return re.sub(r"\{(\w+)\}", value, path)


def test_every_path_answers_a_method_it_lacks_with_405_and_its_methods(server) -> None:
    client, keys, _ = server
    doc = client.get("/openapi.json").json()
    checked = 0
    for path, ops in doc["paths"].items():
        documented = sorted(m.upper() for m in ops)
        url = _concrete(path, doc)
        for method in ("OPTIONS", *(m for m in METHODS if m not in documented)):
            r = client.request(method, url, headers=keys["admin"])
            assert r.status_code == 405, (method, url, r.status_code, r.text)
            assert r.headers["allow"] == ", ".join(documented), (method, url, r.headers)
            assert method in r.json()["detail"] and documented[0] in r.json()["detail"]
            checked += 1
    assert checked > 100


def test_a_literal_path_beside_an_id_path_keeps_its_own_methods(server) -> None:
    """/runs/facets is not run "facets": a PATCH or DELETE there is a 405, not a 422 for an id."""
    client, keys, _ = server
    for method in ("PATCH", "DELETE"):
        r = client.request(method, "/api/v1/runs/facets", headers=keys["admin"])
        assert r.status_code == 405 and r.headers["allow"] == "GET", r.text
    assert client.get("/api/v1/runs/facets", headers=keys["viewer"]).status_code == 200
    # An id that is no integer names no run: 404, on the run and on what hangs below it.
    for url in ("/api/v1/runs/abc", "/api/v1/runs/abc/samples", "/api/v1/runs/-1"):
        r = client.get(url, headers=keys["viewer"])
        assert r.status_code == 404 and r.json()["detail"] == f"no route {url}", r.text


def test_unknown_api_paths_are_404_and_the_console_is_served_around_them(server) -> None:
    client, keys, _ = server
    r = client.get("/api/v1/nothing-here", headers=keys["viewer"])
    assert r.status_code == 404 and r.json() == {"detail": "no route /api/v1/nothing-here"}
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert client.get("/js/api.js").status_code == 200
    assert client.get("/no-such-file.js").status_code == 404
    r = client.post("/index.html")  # the console's files are read-only
    assert r.status_code == 405 and "POST" not in r.headers["allow"]
