"""The cell's shared-memory regions (app/cellproc/ring.py): the ring against TickBuffer, the
seqlocked records, readers and writers in processes of their own, and what the resource trackers
do with a segment when the processes that attached to it or created it end."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from app.cellproc.ring import SEGMENT_PREFIX, Slot, TickRing, Vector, segment_name
from app.subprocs import popen_owned
from controller.record import N_COLUMNS, TickBuffer

_serial = itertools.count()


def _name(part: str = "seg") -> str:
    """A name no other test (nor another run of the suite) uses."""
    return segment_name(f"test{os.getpid()}-{next(_serial)}", part)


@pytest.fixture(autouse=True)
def _no_leftovers() -> Iterator[None]:
    """Every test removes what it (or its children) created."""
    yield
    prefix = f"{SEGMENT_PREFIX}-test{os.getpid()}-"
    left = sorted(n for n in os.listdir("/dev/shm") if n.startswith(prefix))
    for n in left:
        os.unlink(f"/dev/shm/{n}")
    assert not left, f"segments left behind: {left}"


def _exists(name: str) -> bool:
    return os.path.exists(f"/dev/shm/{name}")


# --- other processes ---------------------------------------------------------------------------


# A Slot's payload for its k-th write: its length and its bytes both depend on k, so a read that
# mixes two writes shows. The same formula is in CHILD.
def _payload(k: int, size: int) -> bytes:
    return bytes([k % 251]) * (k * 7919 % (size + 1))


CHILD = r"""
import select, sys
import numpy as np
from app.cellproc.ring import Slot, TickRing, Vector

LIMIT = 50_000_000  # a bound, should the test never say stop


def stop_asked():
    # The test closes our stdin to say stop: it is readable (at EOF) from then on.
    return bool(select.select([sys.stdin], [], [], 0)[0])


def payload(k, size):
    return bytes([k % 251]) * (k * 7919 % (size + 1))


mode, name = sys.argv[1], sys.argv[2]
if mode == "ring-writer":  # rows whose every column is the row's index, as fast as it can
    cap, ncol = int(sys.argv[3]), int(sys.argv[4])
    seg = TickRing.create(name, cap, ncol)
    print("ready", flush=True)
    j = 0
    while j < LIMIT and not (j % 256 == 0 and stop_asked()):
        seg.append(np.full(ncol, float(j)))
        j += 1
elif mode == "slot-writer":
    size = int(sys.argv[3])
    seg = Slot.create(name, size)
    print("ready", flush=True)
    j = 0
    while j < LIMIT and not (j % 64 == 0 and stop_asked()):
        j += 1
        assert seg.write(payload(j, size)) == 2 * j
elif mode == "vector-writer":
    n = int(sys.argv[3])
    seg = Vector.create(name, n)
    print("ready", flush=True)
    j = 0
    while j < LIMIT and not (j % 64 == 0 and stop_asked()):
        j += 1
        assert seg.write(np.full(n, float(j))) == 2 * j
elif mode == "ring-creator":  # creates, attaches to its own segment too, and waits to be killed
    seg = TickRing.create(name, 16, 3)
    for i in range(5):
        seg.append(np.full(3, float(i)))
    own_reader = TickRing.attach(name)
    print("ready", flush=True)
    sys.stdin.read()
    sys.exit(1)
elif mode == "ring-reader":  # attaches, reads; then waits to be killed, or leaves
    ring = TickRing.attach(name)
    d = ring.drain(0)
    print(len(d.rows), d.cursor, float(d.rows.sum()), flush=True)
    if sys.argv[3] == "wait":
        sys.stdin.read()
        sys.exit(1)
    ring.close()
    sys.exit(0)
elif mode == "raw-attach":  # as ring-reader, without what TickRing.attach does for the tracker
    from multiprocessing.shared_memory import SharedMemory

    shm = SharedMemory(name=name)
    print("attached", flush=True)
    sys.stdin.read()
    sys.exit(1)
else:
    raise SystemExit(f"unknown mode {mode}")
if mode.endswith("-writer"):
    sys.stdin.read()
    seg.close()
    seg.unlink()
    print(j, flush=True)
"""


def _child(*args: str) -> subprocess.Popen[str]:
    """CHILD in a program of its own (so with its own resource tracker), ended with this one."""
    return popen_owned(
        [sys.executable, "-c", CHILD, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _line(proc: subprocess.Popen[str]) -> str:
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        _, err = proc.communicate()
        raise AssertionError(f"the child ended ({proc.returncode}) before it said a line: {err}")
    return line.strip()


def _alive(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is not None:
        _, err = proc.communicate()
        raise AssertionError(f"the writer ended ({proc.returncode}) before the test: {err}")


def _finish(proc: subprocess.Popen[str]) -> tuple[str, str]:
    """Close its stdin (a writer stops, removes its segment and exits; a waiting child exits) and
    wait for EOF on its output. The child's resource tracker holds the child's stderr until it
    has done its cleanup and ended, so this returns only once the tracker is gone too."""
    out, err = proc.communicate(timeout=300)
    return out, err


def _kill(proc: subprocess.Popen[str]) -> str:
    """SIGKILL the child alone (not its group: its tracker lives on to clean up), and wait for
    its tracker as `_finish` does; the tracker's output."""
    proc.kill()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == -9
    return err


@pytest.fixture
def stopped_children() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=300)


# --- names -------------------------------------------------------------------------------------


def test_segment_name() -> None:
    assert segment_name("cell-1", "ring") == "polishcell-cell-1-ring"
    assert segment_name("A_b.9", "x" * 40) == f"polishcell-A_b.9-{'x' * 40}"
    assert SEGMENT_PREFIX == "polishcell"


@pytest.mark.parametrize("bad", ["", "a b", "a/b", "x" * 41, "ü", "cell\n", "a:b", "/x"])
def test_segment_name_rejects(bad: str) -> None:
    with pytest.raises(ValueError):
        segment_name(bad, "ring")
    with pytest.raises(ValueError):
        segment_name("cell", bad)


# --- the ring, in this process -----------------------------------------------------------------


def test_round_trip() -> None:
    name = _name()
    ring = TickRing.create(name, 8, 3)
    try:
        reader = TickRing.attach(name)
        assert (reader.name, reader.capacity, reader.n_columns) == (name, 8, 3)
        empty = reader.drain(0)
        assert empty.rows.shape == (0, 3) and (empty.cursor, empty.dropped) == (0, 0)
        rows = np.arange(15.0).reshape(5, 3)
        for r in rows:
            ring.append(r)
        assert ring.written == reader.written == 5
        d = reader.drain(0)
        assert np.array_equal(d.rows, rows) and (d.cursor, d.dropped) == (5, 0)
        again = reader.drain(d.cursor)
        assert len(again.rows) == 0 and (again.cursor, again.dropped) == (5, 0)
        # A copy: what the reader holds does not change as the ring does.
        d.rows[0, 0] = -1.0
        ring.append(np.full(3, 7.0))
        assert reader.drain(0).rows[0, 0] == 0.0 and d.rows[0, 0] == -1.0
        reader.close()
    finally:
        ring.close()
        ring.unlink()
    assert not _exists(name)


def test_wrap_around_without_loss() -> None:
    name = _name()
    ring = TickRing.create(name, 8, 2)
    try:
        reader = TickRing.attach(name)
        cursor, seen = 0, []
        for i in range(50):
            ring.append(np.array([i, -i], dtype=float))
            if i % 5 == 4:  # five rows at a time: the ring wraps many times, no reader falls out
                d = reader.drain(cursor)
                assert d.dropped == 0
                seen.append(d.rows)
                cursor = d.cursor
        got = np.concatenate(seen)
        assert np.array_equal(got[:, 0], np.arange(50.0)) and np.array_equal(got[:, 1], -got[:, 0])
        reader.close()
    finally:
        ring.close()
        ring.unlink()


def test_reader_that_fell_behind() -> None:
    name = _name()
    ring = TickRing.create(name, 8, 1)
    try:
        for i in range(30):
            ring.append(np.array([float(i)]))
        reader = TickRing.attach(name)
        d = reader.drain(0)  # 22 rows overwritten; the newest 8 remain
        assert d.rows[:, 0].tolist() == list(range(22, 30)) and (d.cursor, d.dropped) == (30, 22)
        d = reader.drain(20)
        assert d.rows[:, 0].tolist() == list(range(22, 30)) and (d.cursor, d.dropped) == (30, 2)
        # At most max_rows, the oldest of them: the reader pages on from its cursor.
        d = reader.drain(0, max_rows=3)
        assert d.rows[:, 0].tolist() == [22, 23, 24] and (d.cursor, d.dropped) == (25, 22)
        d = reader.drain(d.cursor, max_rows=100)
        assert d.rows[:, 0].tolist() == list(range(25, 30)) and (d.cursor, d.dropped) == (30, 0)
        # A cursor beyond the end (a ring that started over): nothing, and the end to go on from.
        d = reader.drain(40)
        assert len(d.rows) == 0 and (d.cursor, d.dropped) == (30, 0)
        reader.close()
    finally:
        ring.close()
        ring.unlink()


def test_drains_as_tick_buffer_does() -> None:
    """The same appends and drains, from cursors of every kind, give the same answers."""
    rng = np.random.default_rng(7)
    name = _name()
    ring = TickRing.create(name, 16, N_COLUMNS)
    buf = TickBuffer(16)
    try:
        reader = TickRing.attach(name)
        cursors = [0, 0]  # one reader that keeps up, one that drains rarely
        for step in range(600):
            for _ in range(int(rng.integers(0, 7))):
                row = rng.normal(size=N_COLUMNS)
                ring.append(row)
                buf.append(row)
            assert ring.written == reader.written == buf.written
            which = step % 2
            if which == 1 and step % 10 != 1:
                continue
            cursor = cursors[which]
            if step % 37 == 0:  # a cursor from anywhere: behind the ring, in it, beyond its end
                cursor = int(rng.integers(0, buf.written + 20))
            want = buf.drain(cursor)
            for got in (reader.drain(cursor), ring.drain(cursor)):
                assert (got.cursor, got.dropped) == (want.cursor, want.dropped)
                assert np.array_equal(got.rows, want.rows)
            cursors[which] = want.cursor
        reader.close()
    finally:
        ring.close()
        ring.unlink()


def test_ring_refuses() -> None:
    name = _name()
    ring = TickRing.create(name, 4, 3)
    try:
        with pytest.raises(FileExistsError):
            TickRing.create(name, 4, 3)
        with pytest.raises(ValueError):
            ring.append(np.zeros(4))
        with pytest.raises(ValueError):
            ring.append(np.zeros((1, 3)))
        with pytest.raises(ValueError):
            ring.drain(-1)
        with pytest.raises(ValueError):
            ring.drain(0, max_rows=0)
        reader = TickRing.attach(name)
        with pytest.raises(RuntimeError):
            reader.append(np.zeros(3))  # one writer: the creator
        with pytest.raises(RuntimeError):
            reader.unlink()
        reader.close()
        reader.close()  # twice is fine
        with pytest.raises(ValueError):
            reader.drain(0)
        assert ring.written == 0
    finally:
        ring.close()
        ring.unlink()  # after close, as the cell does it
        ring.unlink()  # and twice is fine
    with pytest.raises(ValueError):
        TickRing.create(_name(), 0, 3)


@pytest.mark.parametrize("kind", [TickRing, Slot, Vector])
def test_attach_missing_raises(kind: type[TickRing | Slot | Vector]) -> None:
    with pytest.raises(FileNotFoundError):
        kind.attach(_name())


def test_create_taken_name_raises() -> None:
    name = _name()
    slot = Slot.create(name, 16)
    try:
        for make in (lambda: Slot.create(name, 16), lambda: Vector.create(name, 2)):
            with pytest.raises(FileExistsError):
                make()
        with pytest.raises(ValueError):  # a segment of another kind
            TickRing.attach(name)
        with pytest.raises(ValueError):
            Vector.attach(name)
    finally:
        slot.close()
        slot.unlink()


def test_attach_before_the_creator_is_done() -> None:
    """A segment not yet sized, or whose header is not written yet (zeros), is not there yet
    for a reader. (Made with plain file calls: a SharedMemory made here would be registered
    with this process's tracker, which attach would cancel.)"""
    name = _name()
    fd = os.open(f"/dev/shm/{name}", os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    try:
        for size in (0, 4096):
            os.ftruncate(fd, size)
            for kind in (TickRing, Slot, Vector):
                with pytest.raises(FileNotFoundError):
                    kind.attach(name)
    finally:
        os.close(fd)
        os.unlink(f"/dev/shm/{name}")


# --- Slot and Vector, in this process ----------------------------------------------------------


def test_slot() -> None:
    name = _name()
    slot = Slot.create(name, 10)
    try:
        reader = Slot.attach(name)
        assert reader.size == 10
        assert slot.version == reader.version == 0 and reader.read() is None
        assert slot.write(b"abc") == 2 and reader.read() == (2, b"abc")
        assert slot.write(b"0123456789") == 4 and reader.read() == (4, b"0123456789")
        assert slot.write(b"") == 6 and reader.read() == (6, b"")
        with pytest.raises(ValueError):
            slot.write(b"x" * 11)
        assert reader.version == 6  # a refused write changes nothing
        # The writer a protocol names need not be the creator (the server writes the STOP).
        assert reader.write(b"stop") == 8 and slot.read() == (8, b"stop")
        reader.close()
    finally:
        slot.close()
        slot.unlink()


def test_slot_read_never_returns_a_write_in_progress() -> None:
    name = _name()
    slot = Slot.create(name, 8)
    try:
        assert slot.write(b"whole") == 2
        # A writer that died between its two increments leaves the counter odd.
        slot._hdr[slot._SEQ] = 3
        slot._data[:5] = np.frombuffer(b"TORN!", dtype=np.uint8)
        assert slot.version == 3 and slot.read() is None
        # The next writer goes on past it: a new even version, and a whole record.
        assert slot.write(b"next") == 6 and slot.read() == (6, b"next")
    finally:
        slot.close()
        slot.unlink()


def test_vector() -> None:
    name = _name()
    vec = Vector.create(name, 4)
    try:
        reader = Vector.attach(name)
        assert reader.n == 4 and reader.read() is None and reader.version == 0
        assert vec.write(np.arange(4.0)) == 2
        got = reader.read()
        assert got is not None and got[0] == 2 and got[1].tolist() == [0, 1, 2, 3]
        got[1][:] = 9.0  # a copy
        again = reader.read()
        assert again is not None and again[1].tolist() == [0, 1, 2, 3]
        with pytest.raises(ValueError):
            vec.write(np.zeros(5))
        assert vec.write(np.full(4, np.nan)) == 4
        got = reader.read()
        assert got is not None and got[0] == 4 and np.isnan(got[1]).all()
        reader.close()
    finally:
        vec.close()
        vec.unlink()


# --- a writer in another process ---------------------------------------------------------------


def test_ring_with_a_writer_in_another_process(
    stopped_children: list[subprocess.Popen[str]],
) -> None:
    """The writer appends as fast as it can, rows whose every column is the row's index; this
    reader drains, mostly a few rows at a time so that it stays behind and the writer keeps
    overwriting the oldest rows it is copying. Whatever it keeps must be whole and in order."""
    name, cap, ncol, target = _name(), 64, 8, 300_000
    proc = _child("ring-writer", name, str(cap), str(ncol))
    stopped_children.append(proc)
    assert _line(proc) == "ready"
    ring = TickRing.attach(name)
    try:
        while ring.written < 10 * cap:  # lapped many times over before the first drain
            _alive(proc)
        cursor = kept = dropped = drains = 0
        while cursor < target:
            d = ring.drain(cursor, max_rows=None if drains % 8 == 0 else 5)
            first = cursor + d.dropped
            assert d.rows.shape == (d.cursor - first, ncol) and d.cursor <= ring.written
            want = np.arange(first, d.cursor, dtype=float)[:, None]
            if not np.array_equal(d.rows, np.broadcast_to(want, d.rows.shape)):
                i = int(np.flatnonzero((d.rows != want).any(axis=1))[0])
                raise AssertionError(f"row {first + i} read as {d.rows[i].tolist()}")
            kept += len(d.rows)
            dropped += d.dropped
            drains += 1
            cursor = d.cursor
            if drains % 1000 == 0:
                _alive(proc)
        assert kept + dropped == cursor
        assert dropped >= 9 * cap  # at least the first drain's
        assert kept > 0
    finally:
        ring.close()
    out, err = _finish(proc)
    assert proc.returncode == 0, err
    assert int(out.split()[-1]) >= cursor  # rows it wrote
    assert not _exists(name)


def test_slot_with_a_writer_in_another_process(
    stopped_children: list[subprocess.Popen[str]],
) -> None:
    name, size, target = _name(), 1 << 16, 20_000
    proc = _child("slot-writer", name, str(size))
    stopped_children.append(proc)
    assert _line(proc) == "ready"
    slot = Slot.attach(name)
    try:
        last = whole = reads = 0
        while last < 2 * target:
            got = slot.read()
            reads += 1
            if reads % 1000 == 0:
                _alive(proc)
            if got is None:  # not written yet, or every try met a write under way
                continue
            version, data = got
            assert version % 2 == 0 and version >= last
            if data != _payload(version // 2, size):
                raise AssertionError(f"version {version}: {len(data)} bytes, not write {version}'s")
            whole += 1
            last = version
        assert whole > 0
    finally:
        slot.close()
    _, err = _finish(proc)
    assert proc.returncode == 0, err


def test_vector_with_a_writer_in_another_process(
    stopped_children: list[subprocess.Popen[str]],
) -> None:
    name, n, target = _name(), 4096, 20_000
    proc = _child("vector-writer", name, str(n))
    stopped_children.append(proc)
    assert _line(proc) == "ready"
    vec = Vector.attach(name)
    try:
        last = whole = reads = 0
        while last < 2 * target:
            got = vec.read()
            reads += 1
            if reads % 1000 == 0:
                _alive(proc)
            if got is None:
                continue
            version, values = got
            assert version % 2 == 0 and version >= last
            if not (values == version // 2).all():
                wrong = np.unique(values).tolist()[:5]
                raise AssertionError(f"version {version} read as a mix of writes {wrong}")
            whole += 1
            last = version
        assert whole > 0
    finally:
        vec.close()
    _, err = _finish(proc)
    assert proc.returncode == 0, err


# --- the processes' resource trackers ----------------------------------------------------------


def _ring_with_rows(name: str) -> TickRing:
    ring = TickRing.create(name, 16, 3)
    for i in range(10):
        ring.append(np.full(3, float(i)))
    return ring


@pytest.mark.parametrize("ending", ["killed", "exits"])
def test_a_reader_ending_leaves_the_segment(
    ending: str, stopped_children: list[subprocess.Popen[str]]
) -> None:
    name = _name()
    ring = _ring_with_rows(name)
    try:
        proc = _child("ring-reader", name, "wait" if ending == "killed" else "leave")
        stopped_children.append(proc)
        assert _line(proc) == f"10 10 {3.0 * sum(range(10))}"
        if ending == "killed":
            err = _kill(proc)
        else:
            _, err = _finish(proc)
            assert proc.returncode == 0, err
        # Its tracker has ended (see _finish) without removing anything.
        assert "leaked" not in err, err
        assert _exists(name)
        again = TickRing.attach(name)
        d = again.drain(0)
        assert d.rows[:, 0].tolist() == list(range(10)) and d.cursor == 10
        again.close()
    finally:
        ring.close()
        ring.unlink()


def test_without_unregistering_the_readers_tracker_removes_the_segment(
    stopped_children: list[subprocess.Popen[str]],
) -> None:
    """What attach guards against: a plain SharedMemory attach, its process killed."""
    name = _name()
    ring = _ring_with_rows(name)
    try:
        proc = _child("raw-attach", name)
        stopped_children.append(proc)
        assert _line(proc) == "attached"
        err = _kill(proc)
        assert "leaked shared_memory" in err
        assert not _exists(name)
        with pytest.raises(FileNotFoundError):
            TickRing.attach(name)
        d = ring.drain(0)  # the creator's mapping outlives the name
        assert d.rows[:, 0].tolist() == list(range(10))
    finally:
        ring.close()
        ring.unlink()  # already gone: nothing to do


def test_a_killed_creators_tracker_removes_its_segment(
    stopped_children: list[subprocess.Popen[str]],
) -> None:
    """The creator keeps its registration, even after it attached to its own segment."""
    name = _name()
    proc = _child("ring-creator", name)
    stopped_children.append(proc)
    assert _line(proc) == "ready"
    reader = TickRing.attach(name)
    try:
        err = _kill(proc)
        assert not _exists(name), err
        with pytest.raises(FileNotFoundError):
            TickRing.attach(name)
        d = reader.drain(0)  # a reader's mapping outlives the name
        assert d.rows[:, 0].tolist() == list(range(5)) and d.cursor == 5
    finally:
        reader.close()
