"""The viser view: its own port on localhost, a scene built once and moved from snapshots, the
path coloured by the pressing force, and nothing in it that acts on the cell or publishes it."""

from __future__ import annotations

import urllib.request

import numpy as np
from viser import _messages

from app.services.viewer import PATH_FORCE_MAX_N, PATH_STEP_M, PathRing, Viewer, force_rgb
from controller.cell import SceneView
from controller.commands import StartDemonstration
from controller.loop import ControlLoop
from controller.snapshot import Snapshot
from sim.commands import SimPush
from tests.app.live import free_port
from tests.helpers import session


class LoopSource:
    """What the view reads (the link's `info`, `snapshot`, `latest_scene`), from a loop driven
    headless in this process: the view alone is under test here."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self.info = loop.cell.info

    @property
    def snapshot(self) -> Snapshot | None:
        return self.loop.snapshot

    def latest_scene(self) -> SceneView | None:
        snap = self.loop.snapshot
        return None if snap is None or snap.truth is None else snap.truth.scene


def test_view_serves_on_localhost_and_follows_the_tool() -> None:
    s = session()
    viewer = Viewer(LoopSource(s.loop), "127.0.0.1", free_port())
    try:
        page = urllib.request.urlopen(f"http://127.0.0.1:{viewer.port}/", timeout=60).read()
        assert b"<html" in page.lower()
        s.loop.run_for(0.1)
        assert viewer.update()
        names_before = viewer.frame_names
        flange_before = viewer.frame_position("polisher")
        s.loop.submit(StartDemonstration())
        s.loop.submit(SimPush((0.0, 0.0, 10.0), 0.5))
        s.loop.run_for(0.5)
        assert viewer.update()
        assert viewer.frame_names == names_before  # moved, never re-added
        moved = viewer.frame_position("polisher") - flange_before
        assert moved[2] > 0.005  # the tool rose with the push, and so did its frame
        assert "demonstration" in viewer.status_text
        assert viewer.updates == 2
        assert viewer.path.added > 0  # the tool's rise drew path segments
    finally:
        viewer.stop()


def test_view_opens_on_the_cell_and_cannot_publish_it() -> None:
    s = session()
    viewer = Viewer(LoopSource(s.loop), "127.0.0.1", free_port())
    try:
        cam = viewer.server.initial_camera
        origin = s.loop.cell.info.workpiece_origin_m
        # Framed from outside the cell, looking between the arm's base and the workpiece.
        assert np.linalg.norm(cam.position - cam.look_at) > 1.0
        assert 0.0 < cam.look_at[0] < origin[0]
        # viser would open a public tunnel for any client that asks: the request goes unheard.
        handlers = viewer.server._websock_server._incoming_handlers
        assert _messages.ShareUrlRequest not in handlers
        assert not viewer.server.gui._gui_input_handle_from_uuid  # no controls
    finally:
        viewer.stop()


def test_path_is_a_bounded_ring_coloured_by_force() -> None:
    ring = PathRing(n=8, chunk=4)
    ring.add(np.zeros(3), 0.0, False)
    assert ring.added == 0 and np.all(ring.points[:, 0] == ring.points[:, 1])  # zero length
    assert ring.take_dirty() == [0, 1]
    ring.add(np.array([2 * PATH_STEP_M, 0.0, 0.0]), 3.0, True)
    assert ring.take_dirty() == [0] and ring.take_dirty() == []  # only the chunk written to
    ring = PathRing(n=8, chunk=4)
    ring.add(np.zeros(3), 0.0, False)
    for i in range(1, 21):
        assert ring.add(np.array([i * 2 * PATH_STEP_M, 0.0, 0.0]), 3.0 * i, True)
    assert ring.added == 20 and ring.points.shape == (8, 2, 3)  # the oldest were overwritten
    assert not ring.add(np.array([40 * PATH_STEP_M + 1e-4, 0.0, 0.0]), 10.0, True)  # too short
    assert not ring.add(np.array([1.0, 1.0, 0.0]), 10.0, True)  # a jump starts anew
    assert ring.added == 20
    light, hard = force_rgb(0.0)[0], force_rgb(PATH_FORCE_MAX_N * 2)[0]
    assert tuple(hard) == (253, 231, 37) and tuple(light) == (68, 1, 84)
    assert tuple(force_rgb(50.0, in_contact=False)[0]) == (150, 150, 150)
    newest = (ring.added - 1) % 8
    assert tuple(ring.colors[newest, 0]) == tuple(force_rgb(60.0)[0])
