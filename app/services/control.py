"""Who may move the robot: the cell's own screen (Local) or the MES (Remote), one at a time.

A caller's location is how it signed in: the session cookie is the cell's screen, an API key the
MES. Motion commands from the location without control are refused with the holder's name; the
STOP, a run's stop and a work order's cancel are accepted from anywhere. The location lives in
memory: a server starts with Remote in control.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from pydantic_core import to_jsonable_python

from app.services.errors import Conflict

Emit = Callable[[dict[str, Any]], None]


class Location(enum.StrEnum):
    LOCAL = "local"  # the cell's screen (a browser signed in with the session cookie)
    REMOTE = "remote"  # the MES and scripts (an API key)


HOLDER = {Location.LOCAL: "Local (the cell's screen)", Location.REMOTE: "Remote (the MES)"}
STARTED_BY = "server start"


@dataclass(frozen=True)
class ControlState:
    location: Location
    changed_at: datetime
    changed_by: str  # the role that handed control over, or STARTED_BY


class Control:
    """The control location, safe to read and change from any thread."""

    def __init__(self, emit: Emit) -> None:
        self._emit = emit
        self._lock = threading.Lock()
        self._state = ControlState(Location.REMOTE, datetime.now(UTC), STARTED_BY)

    @property
    def state(self) -> ControlState:
        return self._state

    @property
    def location(self) -> Location:
        return self._state.location

    def hand_to(self, location: Location, by: str) -> ControlState:
        """Give control to `location` (taken by the caller's own side, or given to the other);
        the same location again changes nothing."""
        with self._lock:
            if self._state.location is location:
                return self._state
            self._state = state = ControlState(location, datetime.now(UTC), by)
            # Inside the lock, so that listeners hear changes in the order they happened; the
            # listeners hand over without waiting.
            self._emit(to_jsonable_python({"type": "control", **vars(state)}))
        return state

    def check(self, caller: Location | None) -> None:
        """Conflict unless `caller` holds control; None (no authentication) holds it anywhere."""
        holder = self._state.location
        if caller is not None and caller is not holder:
            raise Conflict(f"{HOLDER[holder]} has control: take control first")
