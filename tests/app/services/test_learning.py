"""Which demonstrations training takes."""

from __future__ import annotations

from app.services.learning import MIN_DEMONSTRATION_S, untrainable
from app.tables import Run, RunKind, RunStatus


def _demo(run_id: int, n_samples: int, status: RunStatus = RunStatus.COMPLETED) -> Run:
    return Run(
        id=run_id,
        kind=RunKind.DEMONSTRATION.value,
        surface_id=1,
        status=status.value,
        sample_rate_hz=500.0,
        n_samples=n_samples,
    )


def test_a_demonstration_ended_at_its_start_is_not_trained_on() -> None:
    long_enough = int(MIN_DEMONSTRATION_S * 500)
    assert untrainable([_demo(1, long_enough), _demo(2, 5000, RunStatus.STOPPED)]) == ""
    why = untrainable([_demo(1, long_enough), _demo(3, 8), _demo(4, long_enough - 1)])
    assert why == f"runs [3, 4] shorter than {MIN_DEMONSTRATION_S:g} s", why
    # A run refused for how it ended is named for that, not for its length too.
    assert untrainable([_demo(5, 8, RunStatus.FAULTED)]) == (
        "run [5] faulted (a safety stop ended it)"
    )
