"""The viser view: its own port on localhost, a scene built once and moved from snapshots."""

from __future__ import annotations

import urllib.request

from app.services.viewer import Viewer
from controller.commands import SimPush, StartDemonstration
from tests.app.live import free_port
from tests.helpers import session


def test_view_serves_on_localhost_and_follows_the_tool() -> None:
    s = session()
    viewer = Viewer(s.loop, "127.0.0.1", free_port())
    try:
        page = urllib.request.urlopen(f"http://127.0.0.1:{viewer.port}/", timeout=10).read()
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
    finally:
        viewer.stop()
