"""The cell process's real-time set-up, applied in child processes (this one never becomes FIFO,
is never pinned and keeps its collector) and checked against what the kernel says of the child.

Whether SCHED_FIFO is granted depends on the machine (root or CAP_SYS_NICE here, refused in many
containers), so the tests assert that the report agrees with the kernel either way, and force the
refusals they check by asking for what no kernel grants (priority 0, a CPU that does not exist).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from app.cellproc.realtime import BLAS_ENV, Realtime, pick_cpu, single_thread_env

if sys.platform.startswith("linux"):
    import resource

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="scheduling policies and RLIMIT_RTTIME are Linux's"
)

REPO = Path(__file__).resolve().parents[3]
POLICIES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


@dataclass(frozen=True)
class Kernel:
    """The child's state as this process reads it from the kernel, by pid."""

    policy: str
    priority: int
    cpus: tuple[int, ...]
    rttime: tuple[int, int]


def _kernel(pid: int) -> Kernel:
    policy = os.sched_getscheduler(pid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return Kernel(
        policy=POLICIES.get(policy, f"policy {policy}"),
        priority=os.sched_getparam(pid).sched_priority,
        cpus=tuple(sorted(os.sched_getaffinity(pid))),
        rttime=resource.prlimit(pid, resource.RLIMIT_RTTIME),
    )


def _child(body: str, env: dict[str, str] | None = None) -> tuple[Any, Kernel]:
    """Run `body` in a fresh interpreter; it prints one JSON line, then the child waits while the
    kernel is asked about it. Returns the line, decoded, and the kernel's view."""
    code = "import json, os, sys\n" + textwrap.dedent(body) + "\nsys.stdin.readline()\n"
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=env,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # returns once the child has printed, or has died
    kernel = _kernel(proc.pid) if line else None
    _, err = proc.communicate("\n", timeout=120)
    assert proc.returncode == 0 and kernel is not None, err
    return json.loads(line), kernel


def _apply(call: str, setup: str = "") -> tuple[dict[str, Any], str, Kernel]:
    """`apply(...)` in a child after `setup`: its report, its policy before, the kernel's view."""
    out, kernel = _child(
        setup
        + f"""
from app.cellproc.realtime import apply
_before = os.sched_getscheduler(0)
_report = apply({call})
print(json.dumps({{"before": _before, "report": _report.as_dict()}}), flush=True)
"""
    )
    return out["report"], POLICIES[out["before"]], kernel


def _assert_report_is_the_kernels(report: dict[str, Any], kernel: Kernel) -> None:
    assert report["policy"] == kernel.policy
    assert report["priority"] == kernel.priority
    assert tuple(report["cpus"]) == kernel.cpus
    if report["rttime_us"] is None:
        # Not set: the child still has the limit it inherited from this process.
        assert kernel.rttime == resource.getrlimit(resource.RLIMIT_RTTIME)
    else:
        assert kernel.rttime == (report["rttime_us"], 2 * report["rttime_us"])


def test_apply_reports_what_the_kernel_says_of_the_process() -> None:
    cpu = pick_cpu()
    report, before, kernel = _apply(f"priority=7, rttime_us=300_000, cpu={cpu}")
    assert before == "SCHED_OTHER"
    _assert_report_is_the_kernels(report, kernel)
    if report["policy"] == "SCHED_FIFO":
        assert report["priority"] == 7 and report["rttime_us"] == 300_000
        assert not any("SCHED_FIFO" in w for w in report["warnings"])
    else:  # refused here: time-shared as before, without a limit, and it says why
        assert report["policy"] == "SCHED_OTHER" and report["priority"] == 0
        assert report["rttime_us"] is None
        assert any("SCHED_FIFO" in w and "refused" in w for w in report["warnings"])
    if cpu is not None and not any("pinning" in w for w in report["warnings"]):
        assert report["cpus"] == [cpu]


def test_a_refused_fifo_leaves_the_process_time_shared_with_no_limit_and_a_warning() -> None:
    report, _, kernel = _apply("priority=0")  # FIFO priorities are 1..99: no kernel grants 0
    _assert_report_is_the_kernels(report, kernel)
    assert kernel.policy == "SCHED_OTHER" and kernel.priority == 0
    assert report["rttime_us"] is None
    assert any("SCHED_FIFO at priority 0 refused" in w for w in report["warnings"])


def test_without_fifo_the_process_stays_time_shared_with_no_limit() -> None:
    report, before, kernel = _apply("fifo=False")
    _assert_report_is_the_kernels(report, kernel)
    assert before == kernel.policy == "SCHED_OTHER"
    assert report["rttime_us"] is None
    assert report["cpus"] == sorted(os.sched_getaffinity(0))  # no cpu asked: affinity unchanged
    assert not any("SCHED" in w or "RTTIME" in w for w in report["warnings"])


def test_without_fifo_a_real_time_policy_inherited_from_the_parent_is_dropped() -> None:
    setup = """
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
except OSError:
    pass
"""
    report, before, kernel = _apply("fifo=False", setup)
    if before != "SCHED_FIFO":
        pytest.skip("SCHED_FIFO is not granted here, so nothing real-time can be inherited")
    _assert_report_is_the_kernels(report, kernel)
    assert kernel.policy == "SCHED_OTHER" and report["rttime_us"] is None


def test_a_refused_rttime_limit_is_a_warning_and_the_limit_stays_as_it_was() -> None:
    setup = """
import resource

def _refuse(*args):
    raise ValueError("not allowed to raise maximum limit")

resource.setrlimit = _refuse
"""
    report, _, kernel = _apply("rttime_us=300_000", setup)
    if report["policy"] != "SCHED_FIFO":
        pytest.skip("SCHED_FIFO is not granted here, so no limit is attempted")
    _assert_report_is_the_kernels(report, kernel)
    assert report["rttime_us"] is None
    assert any("RLIMIT_RTTIME" in w and "refused" in w for w in report["warnings"])


def test_pinning_to_a_cpu_that_does_not_exist_is_a_warning_and_the_affinity_stays() -> None:
    report, _, kernel = _apply("fifo=False, cpu=4095")
    _assert_report_is_the_kernels(report, kernel)
    assert report["cpus"] == sorted(os.sched_getaffinity(0))
    assert any("pinning to CPU 4095 refused" in w for w in report["warnings"])


def test_a_rttime_budget_that_is_not_positive_is_refused_before_anything_is_set() -> None:
    out, kernel = _child(
        """
from app.cellproc.realtime import apply
before = os.sched_getscheduler(0)
try:
    apply(rttime_us=0)
    refused = ""
except ValueError as exc:
    refused = str(exc)
print(json.dumps({"before": before, "refused": refused}), flush=True)
"""
    )
    assert "rttime_us" in out["refused"]
    assert kernel.policy == POLICIES[out["before"]]
    assert kernel.rttime == resource.getrlimit(resource.RLIMIT_RTTIME)


def test_single_thread_env_sets_every_blas_thread_variable_to_one() -> None:
    env = single_thread_env()
    assert env == {
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "NUMEXPR_NUM_THREADS": "1",
        "VECLIB_MAXIMUM_THREADS": "1",
    }
    assert set(env) == set(BLAS_ENV)


def _blas_child(env: dict[str, str]) -> dict[str, Any]:
    base = {k: v for k, v in os.environ.items() if k not in BLAS_ENV}
    out, _ = _child(
        """
import numpy  # loaded as the cell process loads it, after its environment is set
from app.cellproc.realtime import apply
print(json.dumps(apply(fifo=False).as_dict()), flush=True)
""",
        env={**base, **env},
    )
    report: dict[str, Any] = out
    return report


def test_a_child_given_single_thread_env_reports_one_blas_thread() -> None:
    report = _blas_child(single_thread_env())
    assert report["blas_threads"] == 1
    assert not any("BLAS" in w for w in report["warnings"])


def test_a_child_that_may_run_blas_on_more_threads_reports_it_with_a_warning() -> None:
    report = _blas_child({"OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "2"})
    assert report["blas_threads"] == 2
    assert any("BLAS may use 2 threads" in w for w in report["warnings"])


def test_pick_cpu_gives_the_last_cpu_with_two_or_more_and_none_with_one() -> None:
    assert pick_cpu(1) is None
    assert pick_cpu(0) is None
    assert pick_cpu(2) == 1
    assert pick_cpu(8) == 7
    mine = sorted(os.sched_getaffinity(0))
    assert pick_cpu() == (mine[-1] if len(mine) >= 2 else None)


def test_pick_cpu_follows_the_affinity_the_process_has() -> None:
    mine = sorted(os.sched_getaffinity(0))
    out, _ = _child(
        f"""
from app.cellproc.realtime import pick_cpu
os.sched_setaffinity(0, {{{mine[0]}}})
one = pick_cpu()
os.sched_setaffinity(0, {set(mine)!r})
print(json.dumps({{"one": one, "all": pick_cpu()}}), flush=True)
"""
    )
    assert out["one"] is None
    assert out["all"] == (mine[-1] if len(mine) >= 2 else None)


def test_after_gc_setup_only_gc_in_slack_collects_and_only_the_youngest_generation() -> None:
    out, _ = _child(
        """
import gc, weakref
from app.cellproc.realtime import gc_in_slack, gc_setup, gc_state

class Node:
    pass

def cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return a

before = gc_state()
gc_setup()
held = cycle()
gc.collect(0)  # it survives a young collection, so it is one generation older now
older = weakref.ref(held)
del held
young = weakref.ref(cycle())
for _ in range(10_000):  # garbage enough that an enabled collector would have run
    cycle()
young_before = young() is not None
gc_in_slack()
print(json.dumps({
    "before": before, "after": gc_state(), "young_before": young_before,
    "young_after": young() is not None, "older_after": older() is not None,
}), flush=True)
"""
    )
    assert out["before"] == "enabled" and out["after"] == "disabled+frozen"
    assert out["young_before"], "the automatic collector still ran"
    assert not out["young_after"], "gc_in_slack left a young cycle"
    assert out["older_after"], "gc_in_slack walked an older generation"


def test_the_report_as_a_dict_is_json_ready() -> None:
    r = Realtime(
        policy="SCHED_FIFO",
        priority=10,
        cpus=(1,),
        rttime_us=500_000,
        gc="disabled+frozen",
        blas_threads=1,
        warnings=("a",),
    )
    d = r.as_dict()
    assert d == {
        "policy": "SCHED_FIFO",
        "priority": 10,
        "cpus": [1],
        "rttime_us": 500_000,
        "gc": "disabled+frozen",
        "blas_threads": 1,
        "warnings": ["a"],
    }
    assert json.loads(json.dumps(d)) == d


def test_a_fifo_loop_that_never_blocks_is_stopped_by_the_kernel() -> None:
    # The child catches SIGXCPU to exit with its own code (no core dump); the spin is bounded in
    # case the limit fails, so a broken guard fails the test instead of holding a core.
    code = f"""
import os, signal, sys, time
from app.cellproc.realtime import apply
signal.signal(signal.SIGXCPU, lambda *_: os._exit(77))
if apply(rttime_us=20_000, cpu={pick_cpu()}).policy != "SCHED_FIFO":
    sys.exit(3)
end = time.monotonic() + 2.0
while time.monotonic() < end:  # a runaway loop: it never makes a blocking call
    pass
sys.exit(0)
"""
    p = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    if p.returncode == 3:
        pytest.skip("SCHED_FIFO is not granted here, so no limit is set")
    assert p.returncode == 77, (p.returncode, p.stderr)
