"""The viser 3D view of the cell, on its own port (127.0.0.1 unless told otherwise).

The scene is built once — a frame per robot link, the tool, the workpiece, the ink circle, the
force arrows — and afterwards only moved, inside `server.atomic()`, from the loop's snapshots at
about 30 Hz. Node names never change, so a new browser tab does not replay a growing history.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from controller.loop import ControlLoop

FORCE_SCALE_M_PER_N = 0.005  # arrow length per newton


class Viewer:
    def __init__(self, loop: ControlLoop, host: str, port: int) -> None:
        import viser

        self.loop = loop
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = int(self.server.get_port())  # viser moves to the next port if this one is taken
        self._frames: dict[str, Any] = {}
        self._ink: Any = None
        self._ink_stamp = -1.0
        self._arrows: Any = None
        self._label: Any = None
        self.updates = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._built = False

    def _build(self, scene: Any) -> None:
        s = self.server.scene
        origin = scene.workpiece_origin
        s.add_box(
            "/cell/workpiece",
            color=(240, 240, 240),
            dimensions=(0.4, 0.4, 0.02),
            position=origin - np.array([0.0, 0.0, 0.01]),
        )
        for name in scene.body_names[1:]:
            self._frames[name] = s.add_frame(
                f"/cell/robot/{name}", axes_length=0.05, axes_radius=0.004
            )
        self._frames["polisher"].visible = True
        s.add_cylinder(
            "/cell/robot/polisher/pad",
            radius=0.0625,
            height=0.012,
            color=(60, 60, 60),
            position=(0.0, 0.0, 0.126),
        )
        pts = np.column_stack([scene.ink_xy, np.full(len(scene.ink_xy), 0.0005)])
        self._ink = s.add_point_cloud(
            "/cell/ink",
            points=(pts + origin).astype(np.float32),
            colors=np.zeros((len(pts), 3), dtype=np.uint8),
            point_size=0.002,
            precision="float32",
        )
        seg = np.zeros((2, 2, 3), dtype=np.float32)
        self._arrows = s.add_line_segments(
            "/cell/forces",
            points=seg,
            colors=np.array([[[220, 40, 40]] * 2, [[40, 120, 220]] * 2], dtype=np.uint8),
            thickness=0.004,
        )
        self._label = s.add_label("/cell/status", "starting", position=(0.2, -0.2, 0.3))
        self._built = True

    def update(self) -> bool:
        snap = self.loop.snapshot
        if snap is None:
            return False
        scene = snap.truth.scene if snap.truth is not None else None
        if scene is None:
            return False
        if not self._built:
            self._build(scene)
        with self.server.atomic():
            for i, name in enumerate(scene.body_names):
                frame = self._frames.get(name)
                if frame is not None:
                    frame.position = scene.xpos[i]
                    frame.wxyz = scene.xquat[i]
            if scene.t_s - self._ink_stamp > 0.5:  # ink changes slowly: twice a second
                self._ink_stamp = scene.t_s
                left = np.clip(scene.ink_left, 0.0, 1.0)
                shade = (255 * (1.0 - left)).astype(np.uint8)
                self._ink.colors = np.stack([shade, shade, shade], axis=1)
            tcp = snap.pos_m
            seg = np.array(
                [
                    [tcp, tcp + FORCE_SCALE_M_PER_N * snap.f_h],
                    [tcp, tcp + FORCE_SCALE_M_PER_N * snap.f_env],
                ],
                dtype=np.float32,
            )
            self._arrows.points = np.nan_to_num(seg)
            self._label.text = (
                f"{snap.mode.name.lower()} {snap.phase.name.lower()}  "
                f"F_env,n {snap.f_env_n:5.1f} N  ink {snap.ink_removed * 100:4.1f} %"
            )
        self.updates += 1
        return True

    @property
    def frame_names(self) -> frozenset[str]:
        """The scene's body frames (empty until the first update builds them)."""
        return frozenset(self._frames)

    def frame_position(self, name: str) -> np.ndarray:
        """Where the view shows a body's frame now (world, m)."""
        return np.array(self._frames[name].position, dtype=float)

    @property
    def status_text(self) -> str:
        return str(self._label.text) if self._label is not None else ""

    def start(self, rate_hz: float = 30.0) -> None:
        def run() -> None:
            period = 1.0 / rate_hz
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    self.update()
                except Exception as exc:  # a view must never take the server down; say why
                    print(f"viewer: {exc!r}")
                self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

        self._thread = threading.Thread(target=run, name="viser-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.server.stop()
