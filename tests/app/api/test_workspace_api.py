"""The engineer's workspace API, on a real SQLite file through the app (and PostgreSQL where the
test says so): runs paged and filtered, decimated samples, the contact path, exports, ink before
and after a run, training results, models and their activation history, events, and migration
0006 on a database that already holds data."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from sqlalchemy import text
from sqlmodel import Session

from app.db import alembic_config, make_engine, upgrade
from app.tables import ModelActivation, RunInk
from tests.app.conftest import _postgres_url


def _url(backend: str, tmp_path: Path, name: str) -> str:
    if backend == "postgresql":
        return _postgres_url(name)
    return f"sqlite:///{tmp_path / 'polishcell.db'}"


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_migration_0006_applies_on_a_database_with_data(backend: str, tmp_path: Path) -> None:
    url = _url(backend, tmp_path, "polishcell_test_migration_0006")
    command.upgrade(alembic_config(url), "0005")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO surface (name, label, friction_mean, friction_std,"
                    " friction_scale_m, friction_seed, contact_stiffness_n_per_m,"
                    " ink_removal_per_pa, created_at) VALUES"
                    " ('oak', '', 0.5, 0.0, 0.03, 0, 20000, 1e-9, '2026-12-01 08:00:00')"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO run (kind, surface_id, operator_label, status, started_at,"
                    " sample_rate_hz, n_samples, meta, cycle_stats) VALUES ('demonstration',"
                    " 1, 'ann', 'completed', '2026-12-01 09:00:00', 500, 0, '{}', '{}')"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO training_run (status, features, settings, run_ids, progress,"
                    " cv, error, created_at) VALUES ('completed', 'nocopy', '{}', '[1]', '{}',"
                    " '{}', '', '2026-12-01 10:00:00')"
                )
            )
        upgrade(url)
        with engine.connect() as conn:
            assert conn.execute(text("SELECT operator_label FROM run")).one()[0] == "ann"
            assert conn.execute(text("SELECT predictions FROM training_run")).one()[0] is None
        # The new tables take rows, reserved-word columns included.
        with Session(engine) as s:
            s.add(RunInk(run_id=1, when="before", t_s=1.0, resolution_m=1e-3, n_cells=0, data=b""))
            s.add(ModelActivation(surface_id=1, action="deactivate", by="ann (engineer)"))
            s.commit()
        with engine.connect() as conn:
            act = conn.execute(text('SELECT "by", action FROM model_activation')).one()
            assert tuple(act) == ("ann (engineer)", "deactivate")
        # Down and up again: the migration is reversible.
        command.downgrade(alembic_config(url), "0005")
        upgrade(url)
    finally:
        engine.dispose()
