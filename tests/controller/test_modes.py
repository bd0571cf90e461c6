import pytest

from controller.errors import ModeError
from controller.modes import Mode, ModeMachine


def test_allowed_transitions() -> None:
    m = ModeMachine()
    assert m.mode is Mode.IDLE
    m.transition(Mode.DEMONSTRATION)
    m.transition(Mode.IDLE)
    m.transition(Mode.AUTONOMOUS)
    m.transition(Mode.IDLE)
    m.transition(Mode.FAULT)
    m.reset()
    assert m.mode is Mode.IDLE


@pytest.mark.parametrize(
    "start,target",
    [
        (Mode.DEMONSTRATION, Mode.AUTONOMOUS),
        (Mode.AUTONOMOUS, Mode.DEMONSTRATION),
        (Mode.FAULT, Mode.IDLE),
        (Mode.FAULT, Mode.DEMONSTRATION),
    ],
)
def test_invalid_transitions_are_refused_with_a_clear_error(start: Mode, target: Mode) -> None:
    m = ModeMachine()
    if start is Mode.FAULT:
        m.fault()
    else:
        m.transition(start)
    with pytest.raises(ModeError, match=f"cannot go from {start.name.lower()}"):
        m.transition(target)
    assert m.mode is start


def test_reset_only_clears_a_fault() -> None:
    m = ModeMachine()
    with pytest.raises(ModeError, match="reset clears a fault"):
        m.reset()
    m.transition(Mode.DEMONSTRATION)
    m.fault()
    assert m.mode is Mode.FAULT
    with pytest.raises(ModeError, match="only by a safety reset"):
        m.transition(Mode.IDLE)
    m.reset()
    assert m.mode is Mode.IDLE
