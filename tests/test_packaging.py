"""An install from the wheel (the Docker image) carries every package of the tree, subpackages
included, and the migrations."""

from __future__ import annotations

import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_of_the_tree_is_installed() -> None:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    installed = set(find_packages(ROOT, include=conf["packages"]["find"]["include"]))
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("app", "controller", "models", "sim", "bench")
        for p in (ROOT / top).rglob("__init__.py")
        if "migrations" not in p.parts
    }
    assert on_disk <= installed, sorted(on_disk - installed)
    assert {"app.api.routes", "app.services", "app.jobs", "app.usecases"} <= installed
    assert "migrations/versions/*" in conf["package-data"]["app"]
