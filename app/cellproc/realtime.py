"""The real-time set-up of the cell process: scheduling policy, core, a runaway guard, BLAS threads
and the garbage collector.

Why each piece:

- The loop runs in a process of its own, so the GIL is no longer shared with the server: no
  request, JSON encoding or training step can hold the interpreter while a tick is due. What is
  left to contend for is the CPU.
- SCHED_FIFO makes the loop preempt every normal thread on its core, the server's included, the
  moment its sleep ends; under SCHED_OTHER a busy server thread could keep it waiting for a time
  slice. Pinned to one core (`pick_cpu`), the loop never migrates, so its cache stays warm, and
  the server's threads it preempts there are moved by the kernel to the other cores.
- A FIFO thread that never blocks owns its core (all but the share the kernel's real-time
  throttling holds back, 5 % by default). RLIMIT_RTTIME bounds the CPU time it may use
  without a blocking call: past the soft limit the kernel sends SIGXCPU (which ends the process
  unless handled), past the hard limit SIGKILL. The pacer's sleep before each deadline is such a
  blocking call and restarts the count, so a healthy loop never comes near it; a bug that spins,
  or a loop that stays behind its deadlines for the whole budget, is stopped instead of locking a
  core. The server sees the process die and latches a fault.
- A BLAS library starts a pool of worker threads per core when it loads; started after `apply`
  they inherit the loop's priority and core, and a matrix product would wait on threads that
  share one CPU. `single_thread_env()` goes into the child's environment so that numpy loads
  with one thread.
- The collector pauses for as long as the heap it walks. After start-up `gc_setup()` turns the
  automatic collection off and freezes what start-up made (so it is never walked again); the loop
  calls `gc_in_slack()` when a tick leaves time before the next deadline, which collects only the
  youngest generation, where a tick's garbage is.

Every step that the system refuses (no privilege, no such CPU, not Linux) leaves the process as it
was and says so in `Realtime.warnings`: the loop still runs, only with weaker timing. What is
reported is read back from the kernel, not what was asked for.

Scheduling policy and affinity are per thread on Linux: call `apply` from the loop's own thread,
before any other thread is started (threads inherit both when they are created).
"""

from __future__ import annotations

import gc
import importlib
import os
from dataclasses import dataclass
from typing import Any

BLAS_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)


@dataclass(frozen=True)
class Realtime:
    """What the process ended with, as the kernel reports it."""

    policy: str  # "SCHED_FIFO" or "SCHED_OTHER" (another policy's name if one was inherited)
    priority: int  # FIFO priority, 0 for OTHER
    cpus: tuple[int, ...]  # the affinity it ended with
    rttime_us: int | None  # RLIMIT_RTTIME soft limit set, None if not set
    gc: str  # "disabled+frozen", "enabled", ...
    blas_threads: int | None  # None: not known (no library loaded and no variable set)
    warnings: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (lists, not tuples)."""
        return {
            "policy": self.policy,
            "priority": self.priority,
            "cpus": list(self.cpus),
            "rttime_us": self.rttime_us,
            "gc": self.gc,
            "blas_threads": self.blas_threads,
            "warnings": list(self.warnings),
        }


def single_thread_env() -> dict[str, str]:
    """Variables to give the cell process's environment BEFORE it imports numpy (a BLAS library
    reads them once, when it loads)."""
    return {name: "1" for name in BLAS_ENV}


def pick_cpu(n_cpus: int | None = None) -> int | None:
    """A core of its own for the loop where there are two or more: the last CPU of the current
    affinity; None with one CPU (pinning would leave the server nowhere else to run).

    `n_cpus` assumes CPUs 0..n_cpus-1 instead of reading the affinity.
    """
    if n_cpus is None:
        cpus = sorted(_affinity()) if hasattr(os, "sched_getaffinity") else []
        if not cpus:
            count = os.cpu_count() or 1
            cpus = list(range(count))
    else:
        cpus = list(range(n_cpus))
    return cpus[-1] if len(cpus) >= 2 else None


def apply(
    fifo: bool = True, priority: int = 10, rttime_us: int = 500_000, cpu: int | None = None
) -> Realtime:
    """Set up the calling thread for the loop: SCHED_FIFO at `priority` (or SCHED_OTHER when not
    `fifo`), an RLIMIT_RTTIME of `rttime_us` (hard limit twice that) when FIFO was granted, and the
    affinity `{cpu}` when `cpu` is given. Returns what the kernel reports afterwards."""
    if rttime_us <= 0:
        raise ValueError(f"rttime_us must be positive, got {rttime_us}")
    warnings: list[str] = []
    can_schedule = hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")

    if not can_schedule:
        warnings.append("scheduling policies are not available here: the loop runs as it was")
    elif fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:  # PermissionError without CAP_SYS_NICE or an RLIMIT_RTPRIO
            warnings.append(
                f"SCHED_FIFO at priority {priority} refused ({exc}): the loop stays SCHED_OTHER"
            )
    elif _policy() in _realtime_policies():
        # Inherited from a real-time parent: drop it, or the loop would be FIFO without its guard.
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:
            warnings.append(f"could not return to SCHED_OTHER ({exc})")

    rttime: int | None = None
    if can_schedule and _policy() in _realtime_policies():
        rttime, warning = _set_rttime(rttime_us)
        if warning:
            warnings.append(warning)

    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except AttributeError:
            warnings.append(f"CPU affinity is not available here: not pinned to CPU {cpu}")
        except (OSError, ValueError) as exc:  # no such CPU, or outside the cgroup's set
            warnings.append(f"pinning to CPU {cpu} refused ({exc}): affinity unchanged")

    blas = blas_threads()
    if blas != 1:
        warnings.append(
            f"BLAS may use {blas if blas is not None else 'an unknown number of'} threads: "
            "start the process with single_thread_env() before numpy is imported"
        )

    policy = _policy() if can_schedule else None
    return Realtime(
        policy=_policy_name(policy),
        priority=os.sched_getparam(0).sched_priority if can_schedule else 0,
        cpus=tuple(sorted(_affinity())) if hasattr(os, "sched_getaffinity") else (),
        rttime_us=rttime,
        gc=gc_state(),
        blas_threads=blas,
        warnings=tuple(warnings),
    )


def blas_threads() -> int | None:
    """The BLAS thread count: from threadpoolctl when it is installed and a BLAS is loaded, else
    the largest of the thread variables set; None when neither tells."""
    loaded = _loaded_blas_threads()
    if loaded is not None:
        return loaded
    values = []
    for name in BLAS_ENV:
        try:
            values.append(int(os.environ[name]))
        except (KeyError, ValueError):
            continue
    return max(values) if values else None


def _loaded_blas_threads() -> int | None:
    """The largest thread count of the BLAS libraries loaded, by threadpoolctl (not a dependency:
    used only where it is installed)."""
    try:
        threadpoolctl: Any = importlib.import_module("threadpoolctl")
        counts = [
            int(pool["num_threads"])
            for pool in threadpoolctl.threadpool_info()
            if pool.get("user_api") == "blas"
        ]
    except Exception:  # absent, or a version that reports otherwise: the variables still tell
        return None
    return max(counts) if counts else None


def gc_setup() -> None:
    """After start-up: no automatic collection, and what exists now is never walked again."""
    gc.disable()
    gc.freeze()


def gc_in_slack() -> None:
    """Collect the youngest generation only; call it when a tick leaves time before the next
    deadline."""
    gc.collect(0)


def gc_state() -> str:
    """Whether automatic collection runs ("enabled" or "disabled"), with "+frozen" when objects
    sit in the permanent generation."""
    state = "enabled" if gc.isenabled() else "disabled"
    return state + "+frozen" if gc.get_freeze_count() > 0 else state


def _policy() -> int:
    return os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)


def _realtime_policies() -> tuple[int, ...]:
    return tuple(getattr(os, name) for name in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, name))


def _policy_name(policy: int | None) -> str:
    if policy is None:
        return "SCHED_OTHER"  # where policies cannot be set, the loop is time-shared as usual
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE"):
        if getattr(os, name, None) == policy:
            return name
    return f"policy {policy}"


def _affinity() -> set[int]:
    return os.sched_getaffinity(0)


def _set_rttime(rttime_us: int) -> tuple[int | None, str | None]:
    """Set the RLIMIT_RTTIME soft limit to `rttime_us` and the hard one to twice that; returns the
    soft limit the kernel then reports, or None and why not."""
    try:
        import resource
    except ImportError:
        return None, "RLIMIT_RTTIME is not available here: a runaway FIFO loop is not stopped"
    limit = getattr(resource, "RLIMIT_RTTIME", None)
    if limit is None:
        return None, "RLIMIT_RTTIME is not available here: a runaway FIFO loop is not stopped"
    try:
        resource.setrlimit(limit, (rttime_us, 2 * rttime_us))
    except (OSError, ValueError) as exc:  # ValueError: raising the hard limit needs privilege
        return None, f"RLIMIT_RTTIME of {rttime_us} µs refused ({exc}): a runaway is not stopped"
    return resource.getrlimit(limit)[0], None
