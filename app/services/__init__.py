"""Services the routes use: the run lifecycle (`cell`), the recorder, and run records."""

from app.services.cell import CellService, await_ticket
from app.services.errors import Conflict, NotFound
from app.services.recorder import Recorder
from app.services.runs import (
    finish_run,
    load_rows,
    mark_interrupted,
    seed_surfaces,
    surface_spec,
)

__all__ = [
    "CellService",
    "Conflict",
    "NotFound",
    "Recorder",
    "await_ticket",
    "finish_run",
    "load_rows",
    "mark_interrupted",
    "seed_surfaces",
    "surface_spec",
]
