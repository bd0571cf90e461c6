"""Modes and autonomous phases, and the transitions allowed between modes."""

from __future__ import annotations

import enum

from controller.errors import ModeError


class Mode(enum.IntEnum):
    IDLE = 0
    DEMONSTRATION = 1
    AUTONOMOUS = 2
    FAULT = 3


class Phase(enum.IntEnum):
    NONE = 0
    APPROACH = 1
    TOUCHDOWN = 2
    POLISH = 3
    RETRACT = 4
    BACKOFF = 5  # after a force trip: leaving the surface
    LIFT = 6  # idle: an operator's retract, the pad lifted off the part
    JOG = 7  # idle: an operator's hold-to-run jog at reduced speed


_ALLOWED: dict[Mode, frozenset[Mode]] = {
    Mode.IDLE: frozenset({Mode.DEMONSTRATION, Mode.AUTONOMOUS, Mode.FAULT}),
    Mode.DEMONSTRATION: frozenset({Mode.IDLE, Mode.FAULT}),
    Mode.AUTONOMOUS: frozenset({Mode.IDLE, Mode.FAULT}),
    Mode.FAULT: frozenset({Mode.FAULT}),  # leaving a fault needs an explicit reset
}


class ModeMachine:
    def __init__(self) -> None:
        self.mode = Mode.IDLE

    def transition(self, target: Mode) -> Mode:
        if target not in _ALLOWED[self.mode]:
            hint = " (a fault is cleared only by a safety reset)" if self.mode is Mode.FAULT else ""
            raise ModeError(
                f"cannot go from {self.mode.name.lower()} to {target.name.lower()}{hint}"
            )
        self.mode = target
        return target

    def fault(self) -> None:
        self.mode = Mode.FAULT

    def reset(self) -> None:
        if self.mode is not Mode.FAULT:
            raise ModeError(f"reset clears a fault; the cell is {self.mode.name.lower()}")
        self.mode = Mode.IDLE
