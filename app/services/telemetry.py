"""Telemetry and event fan-out to websocket clients.

Every ~33 ms the hub drains the cell's ring (its own cursor) and sends each telemetry client one
binary msgpack frame holding every tick since the last frame, all channels, as a float32 block
(not decimated), and the ticks' times again as float64 (`t`): in float32, after 40 min of uptime
ticks 2 ms apart read 1.953 and 2.197 ms apart, and after about 4.5 h they cannot be told apart.
Each client has a small bounded queue; when a client is slow its oldest frames are
dropped, so it never slows another client or the loop.

The events socket carries the state changes a console shows, pushed rather than polled: the
cell's state (`{"type": "cell", …}`, the body of `GET /cell`) as a new client connects, whenever
a field it shows changes, and once a second; modes, safety events, alarms, runs, control
hand-overs and training; and `{"type": "changed", "what": …}` when a request or a job changed a
collection (alarms, models, surfaces, orders, reports, runs).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel

from app.cellproc.link import CellLink
from controller.record import COLUMNS
from controller.safety import SafetyEvent

FRAME_PERIOD_S = 1 / 30
# The cell's state goes to the events socket when a field a console shows changes, and at least
# this often (its timing figures and clock, which change every tick).
CELL_STATE_EVERY_S = 1.0
# The fields whose change is pushed at once (the rest ride on the periodic state).
CELL_STATE_KEY = tuple(
    "mode phase tripped surface active_run in_contact control viewer_url".split()
)
QUEUE_FRAMES = 8
QUEUE_EVENTS = 256  # events are few and small: a client keeps many before losing any


@dataclass(eq=False)
class Client:
    size: int = QUEUE_FRAMES
    queue: asyncio.Queue[bytes] = field(init=False)
    dropped: int = 0

    def __post_init__(self) -> None:
        self.queue = asyncio.Queue(self.size)

    def offer(self, frame: bytes) -> None:
        while True:
            try:
                self.queue.put_nowait(frame)
                return
            except asyncio.QueueFull:
                with contextlib.suppress(asyncio.QueueEmpty):
                    self.queue.get_nowait()
                    self.dropped += 1


def pack_frame(seq: int, rows: np.ndarray, dropped_ticks: int = 0) -> bytes:
    """One frame; `sent_ms` is the server's wall clock (Unix ms) as it leaves the hub, so a client
    on a synchronised clock measures the frame's latency itself."""
    block = np.ascontiguousarray(rows, dtype="<f4")
    t = np.ascontiguousarray(rows[:, 0], dtype="<f8")
    packed: bytes = msgpack.packb(
        {
            "type": "telemetry",
            "seq": seq,
            "n": int(block.shape[0]),
            "columns": list(COLUMNS),
            "dtype": "<f4",
            "dropped_ticks": dropped_ticks,
            "sent_ms": time.time() * 1000.0,
            "data": block.tobytes(),
            "t_dtype": "<f8",
            "t": t.tobytes(),
        }
    )
    return packed


def unpack_frame(frame: bytes) -> tuple[dict[str, Any], np.ndarray]:
    msg = msgpack.unpackb(frame)
    rows = np.frombuffer(bytes(msg["data"]), dtype=msg["dtype"]).reshape(
        msg["n"], len(msg["columns"])
    )
    return msg, rows


class TelemetryHub:
    def __init__(self, loop: CellLink) -> None:
        self.loop = loop
        self.telemetry: set[Client] = set()
        self.events: set[Client] = set()
        self._cursor = loop.buffer.written
        self._seq = 0
        self._task: asyncio.Task[None] | None = None
        self._aio: asyncio.AbstractEventLoop | None = None
        self._last_mode: str | None = None
        self._last_phase: str | None = None
        # What `GET /cell` answers, as a pydantic model (None before the loop's first snapshot);
        # set by the app once the service is up. Pushed as `{"type": "cell", …}`.
        self.cell_state: Callable[[], BaseModel | None] | None = None
        self._cell_key: tuple[Any, ...] | None = None
        self._cell_sent = -math.inf

    def publish_threadsafe(self, msg: dict[str, Any]) -> None:
        """For callers on other threads (the recorder): hand over without waiting."""
        aio = self._aio
        if aio is not None and not aio.is_closed():
            aio.call_soon_threadsafe(self.publish_event, msg)

    def start(self) -> None:
        self._aio = asyncio.get_running_loop()
        self._task = asyncio.create_task(self._run())
        # The link's reader thread hands safety events over without ever waiting on asyncio.
        self.loop.on_safety_event(self._from_loop_thread)

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    def _from_loop_thread(self, event: SafetyEvent, _tripped: SafetyEvent | None) -> None:
        aio = self._aio
        if aio is not None and not aio.is_closed():
            msg = {
                "type": "safety",
                "reason": event.reason.value,
                "detail": event.detail,
                "t_s": event.t_s,
            }
            aio.call_soon_threadsafe(self.publish_event, msg)

    def greet(self, client: Client) -> None:
        """A new events client gets the cell's state at once, not at the next change."""
        state = self.cell_state() if self.cell_state is not None else None
        if state is not None:
            client.offer(msgpack.packb({"type": "cell", **state.model_dump()}))

    def publish_event(self, msg: dict[str, Any]) -> None:
        data: bytes = msgpack.packb(msg)
        for c in list(self.events):
            c.offer(data)

    async def _run(self) -> None:
        # Frames on a fixed schedule, not a fixed sleep after each: the time a frame takes to
        # make and hand out, and the event loop's small delays, do not add up into a lower rate.
        # A frame that is due already (the server is overloaded) waits a whole period from now,
        # as it did before: frames never come back to back, so the requests still get their
        # turn, and no burst follows a stall.
        next_t = time.monotonic()
        while True:
            next_t += FRAME_PERIOD_S
            delay = next_t - time.monotonic()
            if delay <= 0.0:
                next_t, delay = time.monotonic() + FRAME_PERIOD_S, FRAME_PERIOD_S
            await asyncio.sleep(delay)
            try:
                self.tick()
            except Exception as exc:  # one bad frame must not end telemetry for good
                print(f"telemetry: {exc!r}", flush=True)

    def tick(self) -> None:
        d = self.loop.buffer.drain(self._cursor)
        self._cursor = d.cursor
        if len(d.rows) and self.telemetry:
            frame = pack_frame(self._seq, d.rows, d.dropped)
            self._seq += 1
            for c in list(self.telemetry):
                c.offer(frame)
        snap = self.loop.snapshot
        if snap is not None:
            mode, phase = snap.mode.name.lower(), snap.phase.name.lower()
            if (mode, phase) != (self._last_mode, self._last_phase):
                self._last_mode, self._last_phase = mode, phase
                self.publish_event({"type": "mode", "mode": mode, "phase": phase, "t_s": snap.t_s})
        if self.events:
            self.push_cell_state()

    def push_cell_state(self, force: bool = False) -> None:
        """The cell's state to the events socket's clients: when a shown field changed, when
        `CELL_STATE_EVERY_S` has passed, or when forced (a command's answer just changed it)."""
        if self.cell_state is None:
            return
        state = self.cell_state()
        if state is None:
            return
        body = state.model_dump()
        key = tuple(body.get(k) for k in CELL_STATE_KEY)
        now = time.monotonic()
        if not force and key == self._cell_key and now - self._cell_sent < CELL_STATE_EVERY_S:
            return
        self._cell_key, self._cell_sent = key, now
        self.publish_event({"type": "cell", **body})
