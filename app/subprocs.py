"""Child processes that end with the process that started them: the server a test or a benchmark
starts, however its parent ends.

- Each child runs in a session (and so a process group) of its own: `stop_group` ends it and
  whatever it started, and a terminal's Ctrl-C, meant for the parent, does not reach it first.
- The child is given a death signal (Linux `PR_SET_PDEATHSIG`): when the parent dies without
  stopping it, SIGKILL of pytest included, the child receives SIGTERM and runs its own shutdown,
  which ends its children in turn. The kernel sends that signal when the *thread* that forked the
  child ends, so `popen_owned` forks from one thread that lives as long as the process.
"""

from __future__ import annotations

import ctypes
import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from typing import Any

_PR_SET_PDEATHSIG = 1
# Looked up here, not in the child: between fork and exec the child should load nothing.
_prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None


def _death_signal(parent_pid: int, sig: int) -> Callable[[], None]:
    def preexec() -> None:  # in the child, between fork and exec
        if _prctl is not None:
            _prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before the death signal was set
            os._exit(1)

    return preexec


class _Spawner:
    """One daemon thread that forks every owned child: it lives until the process ends, so a
    child's death signal fires only when the process itself is gone."""

    def __init__(self) -> None:
        self._jobs: queue.Queue[tuple[Callable[[], Any], queue.Queue[Any]]] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name="owned-children", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            fn, answer = self._jobs.get()
            try:
                answer.put((True, fn()))
            except BaseException as exc:  # handed back to the caller, raised there
                answer.put((False, exc))

    def run(self, fn: Callable[[], Any]) -> Any:
        answer: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._jobs.put((fn, answer))
        ok, value = answer.get()
        if not ok:
            raise value
        return value


_spawner: _Spawner | None = None
_spawner_lock = threading.Lock()


def popen_owned(args: list[str], **kwargs: Any) -> subprocess.Popen[Any]:
    """`subprocess.Popen(args, **kwargs)` in a session of its own, with SIGTERM as its death
    signal."""
    global _spawner
    with _spawner_lock:
        if _spawner is None:
            _spawner = _Spawner()
        spawner = _spawner
    preexec = _death_signal(os.getpid(), signal.SIGTERM)
    return spawner.run(
        lambda: subprocess.Popen(args, start_new_session=True, preexec_fn=preexec, **kwargs)
    )


def stop_group(proc: subprocess.Popen[Any], timeout_s: float = 60.0) -> int:
    """SIGTERM to the child's whole process group, SIGKILL to what is left after `timeout_s`;
    returns the child's exit status. The deadlines are for a loaded machine: a server's shutdown
    there can take many seconds, and even a killed process ends only once the kernel has it run."""
    if proc.poll() is None:
        _signal_group(proc, signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass
    # The group may outlive its leader (a child the server started): nothing of it stays.
    _signal_group(proc, signal.SIGKILL)
    return proc.wait(60)


def _signal_group(proc: subprocess.Popen[Any], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
