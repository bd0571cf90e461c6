"""docker-compose.yml: the server on PostgreSQL, configured only through settings that exist."""

from __future__ import annotations

from pathlib import Path

import yaml

from app.settings import Settings

ROOT = Path(__file__).resolve().parent.parent


def test_compose_runs_the_cell_on_postgres_with_real_settings() -> None:
    spec = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    cell, db = spec["services"]["cell"], spec["services"]["db"]
    env = cell["environment"]
    fields = {f"POLISHCELL_{name.upper()}" for name in Settings.model_fields}
    assert set(env) <= fields, set(env) - fields
    url = env["POLISHCELL_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://")
    user, rest = url.split("://", 1)[1].split(":", 1)
    password, host = rest.split("@", 1)
    assert user == db["environment"]["POSTGRES_USER"]
    assert password == db["environment"]["POSTGRES_PASSWORD"]
    assert host == f"db:5432/{db['environment']['POSTGRES_DB']}"
    assert cell["depends_on"]["db"]["condition"] == "service_healthy"
    # The settings the compose file gives are valid ones.
    s = Settings(**{k.removeprefix("POLISHCELL_").lower(): v for k, v in env.items()})
    assert s.db_url() == url
    # Only the app's port is published: the 3D view is proxied under /viewer/, viser's own port
    # (no authentication) stays on the container's loopback.
    assert [p.split(":")[-1].split()[0] for p in cell["ports"]] == [str(s.port)]
    # The image installs the lock (with torch's CPU index) and then the project, resolving nothing.
    docker = (ROOT / "Dockerfile").read_text()
    lock = docker.index("pip install --no-deps -r requirements.lock")
    assert "download.pytorch.org/whl/cpu" in docker.splitlines()[docker[:lock].count("\n")]
    assert lock < docker.index("pip install --no-deps --no-build-isolation -e .")
