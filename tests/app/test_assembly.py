"""The one place where the cell is put together (app/assembly.py): the backend setting chooses the
cell, a backend not built yet is a clear error, and the server, the CLI, the use-cases, the
benchmark and the tests' helpers all take their cell from it.

Each caller is caught on its way in: the simulation's builder is replaced by one that notes what
it was asked for and stops there, so nothing is simulated."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app import assembly
from app.assembly import BackendUnavailable, CellPlan, assemble, check_backend
from app.main import create_app
from app.settings import BackendSetting, Settings
from controller.admittance import defaults_for_rate
from controller.config import ControllerConfig
from controller.modes import Mode
from sim.cell import MujocoCell

NOT_BUILT = "the hardware backend .* is not built yet"


class Built(Exception):
    """The builder was reached: what it was asked for."""

    def __init__(self, plan: CellPlan, config: ControllerConfig) -> None:
        super().__init__(plan.surface.name)
        self.plan, self.config = plan, config


@pytest.fixture
def caught(monkeypatch: pytest.MonkeyPatch) -> None:
    def builder(plan: CellPlan, config: ControllerConfig) -> Any:
        raise Built(plan, config)

    monkeypatch.setitem(assembly.BACKENDS, BackendSetting.SIM, builder)


def test_the_simulation_is_built_tared_with_the_controller_config_for_its_rate() -> None:
    s = assemble("chipboard", seed=4, control_hz=250.0)
    assert s.backend is BackendSetting.SIM and isinstance(s.cell, MujocoCell)
    assert s.cell.surface.name == "chipboard" and s.config.seed == 4
    assert s.loop.cell is s.cell and s.loop.config.control_hz == 250.0
    assert s.loop.config.admittance == defaults_for_rate(250.0)
    assert not s.loop.controller.tare_pending and s.loop.snapshot.mode is Mode.IDLE
    # A config that is given is kept, at the rate asked.
    mine = ControllerConfig(admittance=defaults_for_rate(500.0))
    assert assemble(controller=mine, control_hz=1000.0).loop.config == mine.model_copy(
        update={"control_hz": 1000.0}
    )


def test_the_hardware_backend_is_a_clear_error_not_a_crash() -> None:
    with pytest.raises(BackendUnavailable, match=NOT_BUILT):
        check_backend("hardware")
    with pytest.raises(BackendUnavailable, match=NOT_BUILT):
        assemble(backend="hardware")
    with pytest.raises(BackendUnavailable, match="unknown backend 'ur5'; expected one of sim, h"):
        assemble(backend="ur5")
    assert check_backend("sim") is BackendSetting.SIM


def test_a_server_on_the_hardware_backend_refuses_to_start_with_the_reason(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    settings = Settings(data_dir=data, pacing="headless", viewer=False, backend="hardware")
    with pytest.raises(BackendUnavailable, match=NOT_BUILT), TestClient(create_app(settings)):
        pass
    assert not data.exists(), "no database is made for a cell that cannot be built"
    # The command line says so before it starts anything, and exits 2.
    env = {**os.environ, "POLISHCELL_BACKEND": "hardware", "POLISHCELL_DATA_DIR": str(data)}
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--port", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=tmp_path,
    )
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "error: the hardware backend" in p.stderr and "not built yet" in p.stderr
    assert "Traceback" not in p.stderr and not data.exists()


@pytest.mark.usefixtures("caught")
def test_the_cell_process_takes_its_cell_from_the_assembly(tmp_path: Path) -> None:
    from app.cellproc.host import CellHost, HostConfig
    from sim.surfaces import preset

    cfg = HostConfig(
        cell_id="t", socket_path=tmp_path / "c.sock", surface=preset("chipboard"), seed=7,
        control_hz=250.0, pacing="headless",
    )  # fmt: skip
    with pytest.raises(Built) as built:
        CellHost(cfg)
    plan, config = built.value.plan, built.value.config
    assert plan.surface.name == "chipboard" and plan.seed == 7 and config.control_hz == 250.0


def test_the_server_s_settings_reach_its_cell_process(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path, pacing="headless", viewer=False, seed=7, control_hz=250.0
    )
    with TestClient(create_app(settings)) as client:
        link = client.app.state.service.link  # type: ignore[attr-defined]
        assert link.owned and link.child is not None
        args = Path(f"/proc/{link.child.pid}/cmdline").read_bytes().split(b"\0")
        assert args[args.index(b"--seed") + 1] == b"7"
        assert link.config.control_hz == 250.0 and link.info.backend == "mujoco"
        assert link.surface.name == "whiteboard"


@pytest.mark.usefixtures("caught")
def test_the_cli_demo_takes_its_cell_from_the_assembly(tmp_path: Path) -> None:
    from app.cli import main

    args = ["demo", "--surface", "chipboard", "--seed", "3", "--control-hz", "250"]
    with pytest.raises(Built) as built:
        main([*args, "--out", str(tmp_path / "run.csv")])
    plan, config = built.value.plan, built.value.config
    assert plan.surface.name == "chipboard" and plan.seed == 3 and config.control_hz == 250.0


@pytest.mark.usefixtures("caught")
def test_the_use_cases_and_the_benchmark_take_their_cells_from_the_assembly() -> None:
    from app.cli import main
    from app.usecases import runner
    from sim.ink import InkSpec

    cfg = runner.UsecaseConfig(quick=True, seed=5, control_hz=250.0)
    with pytest.raises(Built) as built:
        runner.run_usecases(cfg)  # its first demonstration
    assert built.value.plan.seed == 6 and built.value.config.control_hz == 250.0
    dense = InkSpec(dense_arc_deg=(0.0, 45.0))
    with pytest.raises(Built) as built:
        runner._auto(cfg, object(), "chipboard", "uc", ink=dense)  # type: ignore[arg-type]
    assert built.value.plan.surface.name == "chipboard" and built.value.plan.ink == dense
    with pytest.raises(Built) as built:
        main(["bench", "sim", "--control-hz", "1000", "--seconds", "1", "--repeats", "1"])
    assert built.value.config.control_hz == 1000.0


@pytest.mark.usefixtures("caught")
def test_the_tests_helpers_take_their_cell_from_the_assembly() -> None:
    from tests.helpers import session

    with pytest.raises(Built) as built:
        session("chipboard", control_hz=125.0, seed=2)
    assert built.value.plan.surface.name == "chipboard" and built.value.config.control_hz == 125.0
