"""The server owns a live control loop of the simulated cell and reports its state."""

import time

from fastapi.testclient import TestClient

from app.server import Settings, create_app


def test_health_cell_state_and_first_page() -> None:
    app = create_app(Settings(control_hz=500.0))
    with TestClient(app) as client:
        assert client.get("/api/v1/health").json() == {"status": "ok"}
        first = client.get("/api/v1/cell").json()
        time.sleep(0.5)
        later = client.get("/api/v1/cell").json()
        assert first["backend"] == "mujoco" and first["simulated"] is True
        assert first["mode"] == "idle" and first["tripped"] is None
        assert later["t_s"] > first["t_s"] + 0.2  # the loop runs live, paced to the wall clock
        page = client.get("/")
        assert page.status_code == 200 and "/api/v1/cell" in page.text
        assert client.get("/openapi.json").status_code == 200
