"""The lock file: what `make install` installs, held to pyproject.toml and to the rules a lock for
this machine kind keeps (no machine path, no CUDA packages, the CPU torch, setuptools pinned)."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
PYPROJECT = ROOT / "pyproject.toml"

_spec = importlib.util.spec_from_file_location("lockcheck", ROOT / "tools" / "lockcheck.py")
assert _spec is not None and _spec.loader is not None
lockcheck = importlib.util.module_from_spec(_spec)
sys.modules["lockcheck"] = lockcheck
_spec.loader.exec_module(lockcheck)


def _pins(text: str) -> dict[str, str]:
    return {
        m.group(1).lower(): m.group(2)
        for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", text, re.M)
    }


def test_the_committed_lock_agrees_with_pyproject() -> None:
    assert lockcheck.check(PYPROJECT.read_text(), LOCK.read_text()) == []


def test_the_lock_holds_no_machine_path_no_cuda_a_cpu_torch_and_setuptools() -> None:
    text = LOCK.read_text()
    pins = _pins(text)
    assert "file:/" not in text and "/opt/" not in text and "/root/" not in text
    assert not re.search(r"^\s*(-f|-i|--find-links|--index-url|--extra-index-url)", text, re.M)
    assert [n for n in pins if n.startswith("nvidia")] == []
    assert pins["torch"] == "2.13.0+cpu"
    assert re.fullmatch(r"\d+(\.\d+)+", pins["setuptools"]), pins.get("setuptools")
    # Every line that is not a comment is an exact pin: nothing is resolved at install time.
    loose = [
        ln
        for ln in text.splitlines()
        if ln.strip() and not ln.lstrip().startswith("#") and "==" not in ln
    ]
    assert loose == []
    # The dev tools are locked too.
    for tool in ("ruff", "mypy", "pytest", "schemathesis", "playwright", "pip-tools"):
        assert tool in pins, tool


def _problems(pyproject: str, lock: str) -> str:
    return "\n".join(lockcheck.check(pyproject, lock))


def test_a_lock_that_disagrees_with_pyproject_is_named() -> None:
    py, lock = PYPROJECT.read_text(), LOCK.read_text()
    # A new dependency that was never locked.
    added = py.replace('"tqdm>=4.66",', '"tqdm>=4.66",\n    "left-pad>=1",')
    assert added != py
    assert "left-pad: asked for in pyproject.toml" in _problems(added, lock)
    # A range the locked version falls outside.
    numpy = _pins(lock)["numpy"]
    narrowed = py.replace('"numpy>=1.26"', f'"numpy>{numpy}"')
    assert f"numpy: the lock pins {numpy}, outside" in _problems(narrowed, lock)
    # A dependency removed from pyproject.toml while its pin stays.
    removed = py.replace('    "msgpack>=1.0",\n', "")
    assert removed != py
    assert "msgpack: pinned in the lock for pyproject.toml, which no longer asks" in _problems(
        removed, lock
    )


def test_a_lock_that_breaks_a_rule_is_named() -> None:
    py, lock = PYPROJECT.read_text(), LOCK.read_text()
    with_path = "--find-links /opt/wheels\n" + lock
    assert "a machine path or index option" in _problems(py, with_path)
    with_file = lock + "mypkg @ file:///home/me/mypkg\n"
    assert "a machine path" in _problems(py, with_file)
    cuda = lock.replace("torch==2.13.0+cpu", "torch==2.13.0") + "nvidia-cublas-cu12==12.8.4.1\n"
    problems = _problems(py, cuda)
    assert "CUDA packages in the lock" in problems and "torch must be the CPU build" in problems
    no_setuptools = re.sub(r"^setuptools==.*$", "", lock, flags=re.M)
    assert "setuptools is not pinned" in _problems(py, no_setuptools)


def test_the_check_fails_loudly_from_the_command_line(tmp_path: Path) -> None:
    bad = tmp_path / "pyproject.toml"
    bad.write_text(PYPROJECT.read_text().replace('"tqdm>=4.66",', '"tqdm>=99",'))
    p = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "lockcheck.py"), "--pyproject", str(bad)],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 1
    assert "disagree" in p.stderr and "tqdm: the lock pins" in p.stderr and "make lock" in p.stderr
    ok = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "lockcheck.py")], capture_output=True, text=True
    )
    assert ok.returncode == 0, ok.stderr


@pytest.mark.parametrize("target", ["$(STAMP):"])
def test_the_install_stamp_depends_on_the_lock_and_installs_from_it_alone(target: str) -> None:
    make = (ROOT / "Makefile").read_text()
    rule = make.split(target, 1)[1].split("\n\n", 1)[0]
    prereqs = rule.splitlines()[0].split()
    assert "$(LOCK)" in prereqs and "pyproject.toml" in prereqs
    recipe = rule.splitlines()[1:]
    assert any("pip-sync" in ln and "$(LOCK)" in ln for ln in recipe)
    installs = [ln for ln in recipe if "pip install" in ln or "$(PIP) install" in ln]
    # Nothing resolved from an index: the bootstrap's pins and the project without its deps.
    assert installs and all("--no-deps" in ln for ln in installs), installs
    check = next(i for i, ln in enumerate(recipe) if "lockcheck.py --lock" in ln)
    sync = next(i for i, ln in enumerate(recipe) if "pip-sync" in ln)
    assert check < sync  # a disagreement stops before anything is installed from the lock
