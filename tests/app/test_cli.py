"""`polishcell demo` as a user runs it: a real subprocess writing real files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from app.usecases.runfile import RunFileError, read_run

REQUIRED = (
    "t_s pos_x pos_y pos_z rel_x rel_y rel_z vel_x vel_y vel_z fh_x fh_y fh_z fint_x fint_y "
    "fint_z fenv_x fenv_y fenv_z mu in_contact mode phase ink_removed"
).split()


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_demo_writes_every_tick_with_the_columns_and_metadata(tmp_path: Path, suffix: str) -> None:
    out = tmp_path / f"run{suffix}"
    p = _run(
        "demo", "--surface", "whiteboard", "--operator", "expert", "--cycles", "1", "--seed",
        "1", "--control-hz", "250", "--out", str(out),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "wrote" in p.stdout
    cols, meta = read_run(out)
    for name in REQUIRED:
        assert name in cols, name
    t = cols["t_s"]
    np.testing.assert_allclose(np.diff(t), 1 / 250, atol=1e-9)  # every tick, never resampled
    assert meta["surface"] == "whiteboard" and meta["operator"] == "expert"
    assert meta["seed"] == 1 and meta["control_hz"] == 250
    assert meta["circle_radius_m"] == 0.1 and len(meta["circle_center_wp_m"]) == 3
    contact = cols["in_contact"].astype(bool)
    first = int(np.argmax(contact))
    assert np.all(np.isnan(cols["rel_x"][:first]))  # empty before the first contact
    np.testing.assert_allclose(
        [cols["pos_x"][first], cols["pos_y"][first], cols["pos_z"][first]],
        meta["first_contact_wp_m"],
        atol=1e-9,
    )
    assert set(cols["mode"]) == {"demonstration"}
    assert cols["fh_z"][contact].mean() < 0 and cols["fenv_z"][contact].mean() < 0
    assert 0.2 <= cols["ink_removed"][-1] <= 0.6
    if suffix == ".parquet":
        raw = pq.read_table(out).schema.metadata[b"polishcell"]
        assert json.loads(raw)["format_version"] == 1
    else:
        assert (tmp_path / "run.csv.meta.json").exists()


@pytest.mark.parametrize(
    "args,message",
    [
        (["--out", "run.txt"], "must end in .parquet or .csv"),
        (["--surface", "glass", "--out", "r.csv"], "unknown surface preset 'glass'"),
        (["--control-hz", "300", "--out", "r.csv"], "control rate must be 125–1000 Hz"),
        (["--cycles", "0", "--out", "r.csv"], "expected 1 to 100"),
        (["--operator", "robot", "--out", "r.csv"], "invalid choice"),
    ],
)
def test_demo_refuses_bad_input_with_a_clear_message(
    tmp_path: Path, args: list[str], message: str
) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "demo", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert p.returncode == 2
    assert message in p.stderr
    assert "Traceback" not in p.stderr
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_reading_a_file_without_metadata_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "x.csv"
    bad.write_text("t_s\n0.0\n")
    with pytest.raises(RunFileError, match="no metadata"):
        read_run(bad)


def test_demo_on_a_user_defined_surface_from_a_json_file(tmp_path: Path) -> None:
    spec = {
        "name": "glass",
        "friction_mean": 0.3,
        "friction_std": 0.02,
        "contact_stiffness_n_per_m": 2e4,
        "ink_removal_per_pa": 1e-10,
    }
    (tmp_path / "glass.json").write_text(json.dumps(spec))
    out = tmp_path / "g.csv"
    p = _run("demo", "--surface", str(tmp_path / "glass.json"), "--cycles", "1", "--out", str(out))
    assert p.returncode == 0, p.stderr
    cols, meta = read_run(out)
    assert meta["surface"] == "glass"
    contact = cols["in_contact"].astype(bool) & (np.hypot(cols["vel_x"], cols["vel_y"]) > 0.05)
    assert float(np.median(cols["mu"][contact])) == pytest.approx(0.3, abs=0.05)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**spec, "friction_mean": -1}))
    p = _run("demo", "--surface", str(bad), "--out", str(tmp_path / "b.csv"))
    assert p.returncode == 2 and "cannot use surface file" in p.stderr


def test_bench_server_runs_the_server_at_the_rate_asked_and_prints_it() -> None:
    p = _run("bench", "server", "--control-hz", "250", "--seconds", "2", "--db-rps", "0", "--json")
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    # The rate the server itself reports, not the flag echoed back.
    assert report["control_hz"] == 250.0
    assert report["text"].startswith("server live at 250 Hz")
    assert "(target 250)" in report["text"]
    # Every one of its telemetry clients (10, on one key) was let in and got frames.
    assert report["ws_refused"] == [] and len(report["ws_fps"]) == 10, report
    assert all(f > 0 for f in report["ws_fps"]), report
