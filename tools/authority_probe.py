"""Try the control-authority bypasses an outside probe found, against a running server, with the
API every version has (key sign-in, tickets, control, faults), and print what each one got.

    python tools/authority_probe.py http://127.0.0.1:8000 OPERATOR_KEY ENGINEER_KEY ADMIN_KEY

The cell's screen is a client on 127.0.0.1; the MES and the intruder come from 127.0.0.2. Each line
says whether the bypass was refused. Run it against an older server to see them work there.
"""

from __future__ import annotations

import sys

import httpx
from websockets.exceptions import WebSocketException
from websockets.sync.client import connect

HERE, ELSEWHERE = "127.0.0.1", "127.0.0.2"
DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 50}
PUSH = {"force": [0, 0, -5], "duration_s": 0.2}


def client(base: str, source: str) -> httpx.Client:
    return httpx.Client(
        base_url=base, transport=httpx.HTTPTransport(local_address=source), timeout=30
    )


def main(base: str, op_key: str, eng_key: str, admin_key: str) -> int:
    results: list[tuple[str, bool, str]] = []

    def said(what: str, refused: bool, detail: str) -> None:
        results.append((what, refused, detail))

    with client(base, HERE) as screen, client(base, ELSEWHERE) as far:
        r = screen.post("/api/v1/session", json={"api_key": op_key})
        assert r.status_code == 200, r.text
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        run = screen.post("/api/v1/demonstrations", json=DEMO)
        assert run.status_code == 201, run.text

        r = far.post(
            "/api/v1/control", json={"location": "remote"}, headers={"X-API-Key": admin_key}
        )
        said(
            "a Remote key takes control from Local mid-run",
            r.status_code != 200,
            f"{r.status_code} {r.text[:90]}",
        )
        screen.post("/api/v1/control", json={"location": "local"})

        with client(base, ELSEWHERE) as intruder:
            intruder.post("/api/v1/session", json={"api_key": op_key})
            r = intruder.post("/api/v1/sim/human-force", json=PUSH)
            said(
                "a key's own session from elsewhere acts as Local",
                r.status_code != 200,
                f"{r.status_code} {r.text[:90]}",
            )

        ticket = far.post("/api/v1/ws-ticket", headers={"X-API-Key": op_key}).json()["ticket"]
        with client(base, ELSEWHERE) as intruder:
            intruder.cookies.set("polishcell_session", ticket)
            r = intruder.post("/api/v1/sim/human-force", json=PUSH)
            said(
                "a websocket ticket used as the session cookie",
                r.status_code != 200,
                f"{r.status_code} {r.text[:90]}",
            )

        cookie = screen.cookies["polishcell_session"]
        ws_base = base.replace("http://", "ws://")
        try:
            with connect(
                f"{ws_base}/ws/events?ticket={cookie}",
                proxy=None,
                source_address=(ELSEWHERE, 0),
                open_timeout=10,
            ):
                opened = True
        except (WebSocketException, OSError):
            opened = False
        alive = screen.get("/api/v1/cell").status_code == 200
        if not alive:  # signed out by it: the screen signs in again to go on
            screen.post("/api/v1/session", json={"api_key": op_key})
        said(
            "a session cookie's value used as a ticket",
            not opened and alive,
            f"socket {'opened' if opened else 'refused'}; the session "
            f"{'still works' if alive else 'was signed out'}",
        )

        r = far.post(
            "/api/v1/sim/faults",
            json={"fault": "dropout", "sensor": "handle"},
            headers={"X-API-Key": eng_key},
        )
        said(
            "a Remote engineer injects a fault while Local records",
            r.status_code != 200,
            f"{r.status_code} {r.text[:90]}",
        )
        far.delete("/api/v1/sim/faults", headers={"X-API-Key": eng_key})
        screen.delete("/api/v1/sim/faults")

        r = far.post(
            "/api/v1/surfaces",
            headers={"X-API-Key": admin_key},
            json={
                "name": "..",
                "friction_mean": 0.2,
                "friction_std": 0.01,
                "contact_stiffness_n_per_m": 20000,
                "ink_removal_per_pa": 1e-6,
            },
        )
        said("a surface named ..", r.status_code != 201, f"{r.status_code} {r.text[:90]}")

        state = screen.get("/api/v1/control").json()
        said(
            "control's changed_by names a person, not a role",
            state["changed_by"] not in ("viewer", "operator", "engineer", "admin"),
            f"changed_by = {state['changed_by']!r}",
        )
        screen.post(f"/api/v1/runs/{run.json()['id']}/stop")

    for what, refused, detail in results:
        print(f"{'refused' if refused else 'WORKS  '}  {what}: {detail}")
    return 0 if all(refused for _, refused, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:5]))
