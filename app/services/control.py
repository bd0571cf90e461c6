"""Who may move the robot: the cell's own screen (Local) or the MES (Remote), one at a time.

The cell's own screen decides (ISA-88 practice). A caller is Local only from a local station (a
screen at the cell: `app.services.auth.LocalStations`), and a request with an API key is always
Remote. The rules:
- Local takes control, or hands it to Remote, at any time.
- Remote never takes control from Local. It asks (`ask`), and Local accepts or declines on its
  screen. The one exception: no Local session has been seen for `local_absent_s` and no run is
  active, so nobody is at the cell to ask.
- The STOP, a run's stop and a work order's cancel are accepted from anywhere; every other command
  that moves the cell or changes it needs control (`check`).
The location lives in memory: a server starts with Remote in control.
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

from pydantic_core import to_jsonable_python

from app.services.errors import Conflict

Emit = Callable[[dict[str, Any]], None]


class Location(enum.StrEnum):
    LOCAL = "local"  # a screen at the cell (a local station's browser session)
    REMOTE = "remote"  # the MES, scripts, and browsers elsewhere


HOLDER = {Location.LOCAL: "Local (the cell's screen)", Location.REMOTE: "Remote (the MES)"}
STARTED_BY = "server start"


@dataclass(frozen=True)
class ControlRequest:
    by: str  # the Remote person or system that asks for control
    at: datetime


@dataclass(frozen=True)
class ControlState:
    location: Location
    changed_at: datetime
    changed_by: str  # the person or system that handed control over, or STARTED_BY
    request: ControlRequest | None = None  # Remote's open request for control


class Control:
    """The control location, safe to read and change from any thread."""

    def __init__(
        self,
        emit: Emit,
        local_absent_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._emit = emit
        self._lock = threading.Lock()
        self._clock = clock
        self.local_absent_s = local_absent_s
        self._local_seen: float | None = None  # monotonic time of the last Local request
        self._state = ControlState(Location.REMOTE, datetime.now(UTC), STARTED_BY)

    @property
    def state(self) -> ControlState:
        return self._state

    @property
    def location(self) -> Location:
        return self._state.location

    def seen_local(self) -> None:
        """A Local session made a request: somebody is at the cell's screen."""
        self._local_seen = self._clock()

    def local_absent_for(self) -> float | None:
        """Seconds since a Local session was last seen; None if never since the server started."""
        seen = self._local_seen
        return None if seen is None else self._clock() - seen

    def _set(self, state: ControlState) -> ControlState:
        # Inside the lock, so that listeners hear changes in the order they happened; the
        # listeners hand over without waiting.
        self._state = state
        self._emit(to_jsonable_python({"type": "control", **public(state)}))
        return state

    def hand_to(
        self, location: Location, by: str, caller: Location | None, run_active: bool = False
    ) -> ControlState:
        """Move control to `location` on the request of `by` at `caller` (None: authentication
        is off, which may do anything). The same location again changes nothing. Remote taking
        it from Local is refused (Conflict) unless Local is absent and no run is active."""
        with self._lock:
            current = self._state
            if current.location is location:
                return current
            if caller is Location.REMOTE and location is Location.REMOTE:
                absent = self.local_absent_for()
                if absent is not None and absent < self.local_absent_s:
                    raise Conflict(
                        f"{HOLDER[Location.LOCAL]} has control and was seen {absent:.0f} s ago: "
                        "ask for control (POST /api/v1/control/request) and Local accepts on its "
                        f"screen; Remote may take it only after {self.local_absent_s:g} s "
                        "without Local and with no run active"
                    )
                if run_active:
                    raise Conflict(
                        f"{HOLDER[Location.LOCAL]} has control and a run is active: ask for "
                        "control (POST /api/v1/control/request)"
                    )
            return self._set(ControlState(location, datetime.now(UTC), by))

    def ask(self, by: str, caller: Location | None) -> ControlState:
        """Remote asks Local for control; a second request replaces the first."""
        with self._lock:
            current = self._state
            if caller is not Location.REMOTE:
                raise Conflict("only Remote asks for control; Local takes it")
            if current.location is Location.REMOTE:
                raise Conflict(f"{HOLDER[Location.REMOTE]} has control already")
            return self._set(replace(current, request=ControlRequest(by, datetime.now(UTC))))

    def answer(self, by: str, caller: Location | None, accept: bool) -> ControlState:
        """Local accepts Remote's request (control goes to Remote) or declines it; Remote may
        withdraw its own request (decline)."""
        with self._lock:
            current = self._state
            if current.request is None:
                raise Conflict("Remote has not asked for control")
            if accept:
                if caller is Location.REMOTE:
                    raise Conflict("Local accepts a request for control, on the cell's screen")
                return self._set(ControlState(Location.REMOTE, datetime.now(UTC), by))
            return self._set(replace(current, request=None))

    def check(self, caller: Location | None) -> None:
        """Conflict unless `caller` holds control; None (no authentication) holds it anywhere."""
        holder = self._state.location
        if caller is not None and caller is not holder:
            raise Conflict(f"{HOLDER[holder]} has control: take control first")


def public(state: ControlState) -> dict[str, Any]:
    """The state as the API and the event stream give it."""
    return {
        "location": state.location.value,
        "changed_at": state.changed_at,
        "changed_by": state.changed_by,
        "request": None
        if state.request is None
        else {"by": state.request.by, "at": state.request.at},
    }
