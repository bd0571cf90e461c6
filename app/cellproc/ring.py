"""The cell's shared-memory regions: its tick rows, its latest snapshot, and small records.

The cell process writes; the server's process reads, without a lock and without ever making the
cell wait (`multiprocessing.shared_memory`, one POSIX segment per region):

- `TickRing`: the per-tick record rows (controller/record.py's `COLUMNS`) in a ring, read as
  `TickBuffer` is: `drain(cursor)` hands back what was written since, and counts the rows a slow
  reader lost.
- `Vector`: a fixed float64 vector under a seqlock (the latest snapshot's numbers, every tick).
- `Slot`: up to `size` bytes under a seqlock (a pickled state, a scene, the STOP).

Every segment starts with a 64-byte header of int64 words: a magic number naming the kind, the
layout's version, the sizes, and the counters. The creator writes the magic last, so a reader
that attaches while the creator is still setting up is told the segment is not there yet
(FileNotFoundError) rather than reading a half-made header.

The ring: `capacity + 1` slots after the header (S below), each one int64 tick number (the row's
index, -1 in a slot never written) and the row's `n_columns` float64. The writer writes the row,
then the slot's tick, then bumps the write index. A reader reads the index, copies the slots it
wants, and reads the index again: row i lives in slot i % S until row i + S is written there, and
the writer starts on that row only once the index has reached i + S. So the rows the second read
still vouches for (i > index - S) were whole while they were copied; the others, and any whose
slot's tick is not i, count as dropped. The slot beyond `capacity` is the one the writer may be
filling: with it a reader always gets the last `capacity` rows when the writer is not lapping it,
as from TickBuffer. The rows a reader gets are always consecutive: what it loses is the oldest
end.

The seqlock of `Slot` and `Vector`: the writer increments a 64-bit counter to odd, writes, and
increments it to even; a reader reads the counter (odd: a write is under way, try again), copies,
and reads the counter again: the same even value both times means nothing was written meanwhile.
Readers try a bounded number of times and then give up (None), never returning a torn value and
never spinning for long; the writer never waits.

Why this holds without fences: x86-64 makes stores visible to other cores in program order and
does not reorder loads with other loads (TSO), aligned 8-byte loads and stores are atomic, and
numpy writes an element or a row with plain stores (a large copy's string or non-temporal stores
are ordered, or fenced, before the stores after it). Each step above is a separate call into
numpy, so the compiler cannot move one across another either. A weakly ordered CPU (aarch64)
would need barriers between the steps; this module assumes x86-64.

The resource tracker: on Python 3.11, attaching to a segment by name registers it with the
attaching process's resource tracker, which unlinks it when that process ends, even when it is
killed, and so would destroy the cell's segment whenever a reader goes. `attach` unregisters it
again at once (3.13 and later: `track=False`). The creator keeps its registration: a cell killed
with SIGKILL still has its segments removed, by its own tracker (a process of its own, in the
cell's process group: a SIGKILL to the whole group ends the tracker too, and the segments stay).
A process that attaches to a segment it created itself keeps that registration too. A tracker is
shared by the processes of one multiprocessing family (a spawned or forked child uses its
parent's): a reader in the same family as the creator would, on 3.11, cancel the creator's
registration by attaching, so the cell is started as a program of its own, with its own tracker.
"""

from __future__ import annotations

import re
import struct
import sys
from collections.abc import Callable
from multiprocessing import resource_tracker
from multiprocessing.shared_memory import SharedMemory
from typing import ClassVar, Self, TypeVar

import numpy as np

from controller.record import Drained

_T = TypeVar("_T")

SEGMENT_PREFIX = "polishcell"
_NAME_PART = re.compile(r"[A-Za-z0-9_.-]{1,40}")

_HEADER_WORDS = 8
_HEADER_BYTES = 8 * _HEADER_WORDS
_HEADER = struct.Struct(f"<{_HEADER_WORDS}q")
_WORD = struct.Struct("<q")
_MAGIC, _LAYOUT = 0, 1  # header words every kind has
_LAYOUT_VERSION = 1
_ATTEMPTS = 3  # reads a reader makes before it gives up on a busy writer

# The tracker's names (with the leading "/") of the segments this process created and has not
# unlinked: attaching to one of them keeps the creator's registration.
_created: set[str] = set()


def segment_name(cell_id: str, part: str) -> str:
    """The name of one of a cell's segments: "polishcell-<cell_id>-<part>"."""
    for what, value in (("cell_id", cell_id), ("part", part)):
        if not isinstance(value, str) or _NAME_PART.fullmatch(value) is None:
            raise ValueError(f"{what} must be 1 to 40 of A-Z a-z 0-9 _ . -, not {value!r}")
    return f"{SEGMENT_PREFIX}-{cell_id}-{part}"


def _magic(tag: bytes) -> int:
    return int.from_bytes(tag, "little", signed=True)


def _tracker_name(shm: SharedMemory) -> str:
    # The name the resource tracker knows the segment by: POSIX's, with its leading "/".
    name: str = shm._name  # type: ignore[attr-defined]
    return name


def _create_shm(name: str, size: int) -> SharedMemory:
    shm = SharedMemory(name=name, create=True, size=size)  # FileExistsError passes through
    _created.add(_tracker_name(shm))
    return shm


def _attach_shm(name: str) -> SharedMemory:
    try:
        if sys.version_info >= (3, 13):
            shm = SharedMemory(name=name, track=False)
        else:
            shm = SharedMemory(name=name)
    except ValueError as exc:  # size 0: created, not yet sized by its creator
        raise FileNotFoundError(f"shared memory {name!r} is not ready yet") from exc
    if sys.version_info < (3, 13):
        key = _tracker_name(shm)
        if key not in _created:
            resource_tracker.unregister(key, "shared_memory")
    return shm


class _Segment:
    """One segment: its header, and closing and unlinking it."""

    _KIND: ClassVar[str]
    _MAGIC_VALUE: ClassVar[int]

    def __init__(self, shm: SharedMemory, creator: bool) -> None:
        self._shm = shm
        self._creator = creator
        self._closed = False
        self._unlinked = False
        self.name: str = shm.name
        self._hdr = np.ndarray((_HEADER_WORDS,), dtype=np.int64, buffer=shm.buf)

    @classmethod
    def _open_checked(cls, name: str) -> tuple[SharedMemory, tuple[int, ...]]:
        """Attach, and check the header is this kind's; the header's words."""
        shm = _attach_shm(name)
        try:
            if shm.size < _HEADER_BYTES:
                raise FileNotFoundError(f"shared memory {name!r} is not ready yet")
            buf = shm.buf
            assert buf is not None  # open until closed
            # The magic first, on its own: only once it is there are the other words.
            if _WORD.unpack_from(buf, 8 * _MAGIC)[0] == 0:
                raise FileNotFoundError(f"shared memory {name!r} is not ready yet")
            words: tuple[int, ...] = _HEADER.unpack_from(buf, 0)
            if words[_MAGIC] != cls._MAGIC_VALUE:
                raise ValueError(f"shared memory {name!r} is not a {cls._KIND}")
            if words[_LAYOUT] != _LAYOUT_VERSION:
                raise ValueError(
                    f"{cls._KIND} {name!r} has layout {words[_LAYOUT]}, not {_LAYOUT_VERSION}"
                )
        except BaseException:
            shm.close()
            raise
        return shm, words

    @staticmethod
    def _check_size(shm: SharedMemory, need: int, what: str) -> None:
        if shm.size < need:
            shm.close()
            raise ValueError(f"{what}: the segment has {shm.size} bytes, its header says {need}")

    def _publish(self) -> None:
        """The creator's last step: readers may attach from here on."""
        self._hdr[_LAYOUT] = _LAYOUT_VERSION
        self._hdr[_MAGIC] = self._MAGIC_VALUE

    @classmethod
    def _made(cls, name: str, nbytes: int, build: Callable[[SharedMemory], Self]) -> Self:
        """Create the segment and `build` the object on it (which writes its header words), then
        publish it; a failure leaves no segment behind."""
        shm = _create_shm(name, nbytes)  # FileExistsError passes through
        try:
            seg = build(shm)
            seg._publish()
        except BaseException:
            _created.discard(_tracker_name(shm))
            shm.unlink()  # not closed: the half-made object's arrays still refer to it
            raise
        return seg

    def _live(self) -> None:
        if self._closed:
            raise ValueError(f"{self._KIND} {self.name!r} is closed")

    def _drop_views(self) -> None:
        del self._hdr

    def close(self) -> None:
        """Detach (any process); the segment stays until its creator unlinks it."""
        if self._closed:
            return
        self._closed = True
        self._drop_views()  # the mapping closes only once no array refers to it
        self._shm.close()

    def unlink(self) -> None:
        """Remove the segment (the creator only); readers attached keep their mapping."""
        if not self._creator:
            raise RuntimeError(f"only the creator unlinks {self._KIND} {self.name!r}")
        if self._unlinked:
            return
        self._unlinked = True
        key = _tracker_name(self._shm)
        _created.discard(key)
        try:
            self._shm.unlink()
        except FileNotFoundError:  # removed already: the tracker need not remove it again
            resource_tracker.unregister(key, "shared_memory")

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


class TickRing(_Segment):
    """A ring of float64 rows in one segment. One writer (the cell), any number of readers in
    any process."""

    _KIND = "TickRing"
    _MAGIC_VALUE = _magic(b"pcl-ring")
    _CAPACITY, _N_COLUMNS, _WRITTEN = 2, 3, 4  # header words

    def __init__(self, shm: SharedMemory, creator: bool, capacity: int, n_columns: int) -> None:
        super().__init__(shm, creator)
        self.capacity = capacity
        self.n_columns = n_columns
        self._n_slots = capacity + 1
        self._slots = np.ndarray(
            (capacity + 1, 1 + n_columns), dtype=np.float64, buffer=shm.buf, offset=_HEADER_BYTES
        )
        self._ticks = self._slots.view(np.int64)[:, 0]
        self._rows = self._slots[:, 1:]
        self._next = int(self._hdr[self._WRITTEN])

    @staticmethod
    def _bytes(capacity: int, n_columns: int) -> int:
        return _HEADER_BYTES + 8 * (capacity + 1) * (1 + n_columns)

    @classmethod
    def create(cls, name: str, capacity: int, n_columns: int) -> TickRing:
        """The cell only. Every slot's tick is written here (-1), which makes the ring's pages
        resident before the first tick: the loop takes no page fault as its rows first reach
        them, as TickBuffer.prefault does for a live loop."""
        if capacity < 1 or n_columns < 1:
            raise ValueError(f"capacity and n_columns must be at least 1: {capacity}, {n_columns}")
        return cls._made(
            name, cls._bytes(capacity, n_columns), lambda shm: cls._built(shm, capacity, n_columns)
        )

    @classmethod
    def _built(cls, shm: SharedMemory, capacity: int, n_columns: int) -> TickRing:
        ring = cls(shm, True, capacity, n_columns)
        ring._hdr[cls._CAPACITY] = capacity
        ring._hdr[cls._N_COLUMNS] = n_columns
        ring._ticks[:] = -1
        return ring

    @classmethod
    def attach(cls, name: str) -> TickRing:
        """Readers; FileNotFoundError when there is no such segment (or it is not ready)."""
        shm, words = cls._open_checked(name)
        capacity, n_columns = words[cls._CAPACITY], words[cls._N_COLUMNS]
        cls._check_size(shm, cls._bytes(capacity, n_columns), f"{cls._KIND} {name!r}")
        return cls(shm, False, capacity, n_columns)

    @property
    def written(self) -> int:
        """Rows ever written, as the segment says."""
        self._live()
        return int(self._hdr[self._WRITTEN])

    def append(self, row: np.ndarray) -> None:
        """Writer only: the next row, of shape (n_columns,)."""
        self._live()
        if not self._creator:
            raise RuntimeError(f"only the creator of {self.name!r} writes to it")
        r = np.asarray(row, dtype=np.float64)
        if r.shape != (self.n_columns,):
            raise ValueError(f"a row has shape ({self.n_columns},), not {r.shape}")
        j = self._next
        k = j % self._n_slots
        # The order is the protocol (module docstring): row, then its tick, then the index.
        self._rows[k] = r
        self._ticks[k] = j
        self._hdr[self._WRITTEN] = j + 1
        self._next = j + 1

    def _copy(self, start: int, end: int) -> np.ndarray:
        n_slots = self._n_slots
        i0 = start % n_slots
        i1 = i0 + (end - start)
        if i1 <= n_slots:
            return self._slots[i0:i1].copy()
        return np.concatenate([self._slots[i0:], self._slots[: i1 - n_slots]])

    def drain(self, cursor: int, max_rows: int | None = None) -> Drained:
        """The rows written since `cursor`, oldest first (at most `max_rows`, the oldest of them),
        as a copy; the cursor to pass next time; and how many rows after `cursor` were lost, to
        the ring's wrapping or to the writer overwriting them while they were copied. A cursor
        beyond the ring's end gets no rows and the end as its next cursor, as from TickBuffer."""
        self._live()
        if cursor < 0:
            raise ValueError(f"cursor must be at least 0, not {cursor}")
        if max_rows is not None and max_rows < 1:
            raise ValueError(f"max_rows must be at least 1, not {max_rows}")
        for _ in range(_ATTEMPTS):
            got = self._drain_once(cursor, max_rows)
            # Nothing left of what there was: the writer lapped this reader while it copied, and
            # the newest rows are worth another try. Losing only the oldest end is the ring's
            # normal wrapping, and another try would lose more.
            if len(got.rows) or not got.dropped:
                break
        return got

    def _drain_once(self, cursor: int, max_rows: int | None) -> Drained:
        w0 = int(self._hdr[self._WRITTEN])
        if cursor >= w0:
            return Drained(np.zeros((0, self.n_columns)), w0, 0)
        start = max(cursor, w0 - self.capacity)
        end = w0 if max_rows is None else min(w0, start + max_rows)
        block = self._copy(start, end)
        w1 = int(self._hdr[self._WRITTEN])
        index = np.arange(start, end)
        whole = (index > w1 - self._n_slots) & (block.view(np.int64)[:, 0] == index)
        bad = np.flatnonzero(~whole)
        first = start if bad.size == 0 else start + int(bad[-1]) + 1
        return Drained(np.ascontiguousarray(block[first - start :, 1:]), end, first - cursor)

    def _drop_views(self) -> None:
        del self._slots, self._ticks, self._rows
        super()._drop_views()


class _Seqlocked(_Segment):
    """A seqlock's segment: the counter in header word 3 (odd while a write is under way), the
    data's size in word 2 (in the kind's units: bytes, values), the data after the header."""

    _SIZE, _SEQ = 2, 3  # header words
    _UNIT: ClassVar[str]  # what the size counts

    def __init__(self, shm: SharedMemory, creator: bool, size: int) -> None:
        super().__init__(shm, creator)
        self._view(shm, size)

    def _view(self, shm: SharedMemory, size: int) -> None:
        raise NotImplementedError

    @classmethod
    def _bytes(cls, size: int) -> int:
        raise NotImplementedError

    @classmethod
    def create(cls, name: str, size: int) -> Self:
        """The writer: a new segment for `size` of the kind's units."""
        if size < 1:
            raise ValueError(f"a {cls._KIND} holds at least 1 {cls._UNIT}, not {size}")
        return cls._made(name, cls._bytes(size), lambda shm: cls._built(shm, size))

    @classmethod
    def _built(cls, shm: SharedMemory, size: int) -> Self:
        seg = cls(shm, True, size)
        seg._hdr[cls._SIZE] = size
        return seg

    @classmethod
    def attach(cls, name: str) -> Self:
        """Readers; FileNotFoundError when there is no such segment (or it is not ready)."""
        shm, words = cls._open_checked(name)
        size = words[cls._SIZE]
        cls._check_size(shm, cls._bytes(size), f"{cls._KIND} {name!r}")
        return cls(shm, False, size)

    def _begin_write(self) -> int:
        s = int(self._hdr[self._SEQ])
        # Odd already: a writer died mid-write. The next odd value keeps readers away anyway.
        odd = s + 1 if s % 2 == 0 else s + 2
        self._hdr[self._SEQ] = odd
        return odd

    def _end_write(self, odd: int) -> int:
        self._hdr[self._SEQ] = odd + 1
        return odd + 1

    def _read(self, copy: Callable[[], _T]) -> tuple[int, _T] | None:
        """(version, what `copy` copied) of a whole write; None if never written, or if every
        try found a write under way."""
        self._live()
        for _ in range(_ATTEMPTS):
            s = int(self._hdr[self._SEQ])
            if s == 0:
                return None
            if s % 2:
                continue
            got = copy()
            if int(self._hdr[self._SEQ]) == s:
                return s, got
        return None

    @property
    def version(self) -> int:
        """The counter as it is now, no copy: 0 never written, even when stable, odd while a write
        is under way; a new value means a new write."""
        self._live()
        return int(self._hdr[self._SEQ])


class Slot(_Seqlocked):
    """One seqlock-protected record of variable bytes (at most `size`): a pickled state, a scene.
    One writer per slot (whoever the protocol names), any readers."""

    _KIND = "Slot"
    _UNIT = "byte"
    _MAGIC_VALUE = _magic(b"pcl-slot")
    _LENGTH = 4  # header word

    def _view(self, shm: SharedMemory, size: int) -> None:
        self.size = size
        self._data = np.ndarray((size,), dtype=np.uint8, buffer=shm.buf, offset=_HEADER_BYTES)

    @classmethod
    def _bytes(cls, size: int) -> int:
        return _HEADER_BYTES + size

    def write(self, data: bytes) -> int:
        """Replace the record; the new version (even, increasing). The slot's one writer only."""
        self._live()
        n = len(data)
        if n > self.size:
            raise ValueError(f"{n} bytes do not fit in slot {self.name!r} ({self.size})")
        odd = self._begin_write()
        self._hdr[self._LENGTH] = n
        self._data[:n] = np.frombuffer(data, dtype=np.uint8)
        return self._end_write(odd)

    def read(self) -> tuple[int, bytes] | None:
        """(version, data) of a whole write; None if never written, or if every try found a
        write under way."""

        def copy() -> bytes:
            # Read under the lock like the data: clamped, as a torn length is thrown away anyway.
            n = min(max(int(self._hdr[self._LENGTH]), 0), self.size)
            return self._data[:n].tobytes()

        return self._read(copy)

    def _drop_views(self) -> None:
        del self._data
        super()._drop_views()


class Vector(_Seqlocked):
    """A seqlock-protected fixed float64 vector (the latest snapshot's numbers), written every
    tick."""

    _KIND = "Vector"
    _UNIT = "value"
    _MAGIC_VALUE = _magic(b"pcl-vect")

    def _view(self, shm: SharedMemory, size: int) -> None:
        self.n = size
        self._values = np.ndarray((size,), dtype=np.float64, buffer=shm.buf, offset=_HEADER_BYTES)

    @classmethod
    def _bytes(cls, size: int) -> int:
        return _HEADER_BYTES + 8 * size

    def write(self, values: np.ndarray) -> int:
        """Replace the vector (shape (n,)); the new version (even, increasing)."""
        self._live()
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (self.n,):
            raise ValueError(f"the vector has shape ({self.n},), not {v.shape}")
        odd = self._begin_write()
        self._values[:] = v
        return self._end_write(odd)

    def read(self) -> tuple[int, np.ndarray] | None:
        """(version, a copy of the values) of a whole write; None if never written, or if every
        try found a write under way."""
        return self._read(self._values.copy)

    def _drop_views(self) -> None:
        del self._values
        super()._drop_views()
