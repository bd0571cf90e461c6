"""What a cell process is told: its id, its socket, its workpiece, its pacing and rate, and how
long it waits for its server. A module of its own, light: the server imports it without the
cell's code."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.cellproc.wire import socket_path
from sim.surfaces import SurfaceSpec


@dataclass(frozen=True)
class HostConfig:
    cell_id: str
    socket_path: Path
    surface: SurfaceSpec
    pacing: str = "live"
    control_hz: float = 500.0
    seed: int = 0
    backend: str = "sim"
    heartbeat_s: float = 0.25
    orphan_s: float = 60.0
    realtime: bool = True
    owned: bool = False  # started by a server: it exits when that server says goodbye


def host_config(settings: Any, surface: SurfaceSpec, owned: bool = False) -> HostConfig:
    """The cell the server's settings describe (`polishcell cell` and `serve` read the same
    ones), starting with the workpiece `surface`."""
    return HostConfig(
        cell_id=settings.cell_id,
        socket_path=settings.cell_socket or socket_path(settings.cell_id, settings.data_dir),
        surface=surface,
        pacing=settings.pacing.value,
        control_hz=settings.control_hz,
        seed=settings.seed,
        backend=settings.backend.value,
        heartbeat_s=settings.cell_heartbeat_s,
        orphan_s=settings.cell_orphan_s,
        realtime=settings.cell_realtime,
        owned=owned,
    )
