"""The viser 3D view of the cell: its own port on 127.0.0.1, reached through the app under
`/viewer/` (app/api/viewer_proxy.py).

The scene is built once — the table and the workpiece, the arm as a chain of links, the tool
(housing, pad, handle), the ink circle, the path the pad has taken coloured by its pressing force,
the F_h and F_env arrows — and afterwards only moved, inside `server.atomic()`, from the loop's
snapshots at about 30 Hz, in a thread of its own that only reads snapshots. Node names never
change and the path is a fixed ring of segments, so a new browser tab replays a bounded scene.
The view has no controls: nothing in it acts on the cell.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Protocol

import numpy as np

from controller.cell import CellInfo, SceneView
from controller.snapshot import Snapshot

FORCE_SCALE_M_PER_N = 0.005  # arrow length per newton
ARROW_MIN_N = 0.5  # a force below this shows no arrow (a zero-length arrow is drawn pointing up)
F_H_RGB = (220, 60, 40)
F_ENV_RGB = (40, 110, 200)
PATH_SEGMENTS = 512  # the ring: ~1.5 m of path, over two circles of the marker ring
PATH_CHUNK = 32  # segments per scene node: an update sends only the chunks that changed
PATH_STEP_M = 0.003  # a new segment once the pad has moved this far
PATH_JUMP_M = 0.1  # a step longer than this is a new start (a new workpiece), not a segment
PATH_SEND_S = 0.1  # the path goes to the browsers at most this often
PATH_FORCE_MAX_N = 30.0  # the colour scale's top (F_env,n)
PATH_LIFT_M = 0.002  # drawn just above the surface and the ink
PATH_IDLE_RGB = (150, 150, 150)  # out of contact
INK_SEND_S = 0.5  # ink changes slowly: twice a second of cell time
# viridis at 0, ¼, ½, ¾, 1: dark for a light touch, yellow for the hardest press.
_VIRIDIS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float
)
ARM_BODIES = ("link1", "link2", "link3", "link4", "link5", "link6", "flange")
TOOL_BODIES = ("polisher", "handle")
# The tool's shapes in their bodies' frames (sim/scene.py): housing and pad along the flange's z.
HOUSING = {"radius": 0.045, "height": 0.12, "z": 0.06}
PAD = {"radius": 0.0625, "height": 0.012, "z": 0.126}
GRIP_FROM_TO = ((0.0, 0.0, 0.0), (0.06, 0.0, -0.05))  # the handle's capsule, handle frame
GRIP_RADIUS_M = 0.015
LEGEND = (
    "**3D view** (read only)\n\n"
    f"Path: the pad's last ~{PATH_SEGMENTS * PATH_STEP_M:.1f} m, coloured by F_env,n from "
    f"0 N (dark violet) to {PATH_FORCE_MAX_N:.0f} N (yellow); grey out of contact.\n\n"
    "Arrows: F_h at the handle (red), F_env at the pad (blue), "
    f"{FORCE_SCALE_M_PER_N * 1e3:.0f} mm per N."
)


def force_rgb(f_env_n: np.ndarray | float, in_contact: bool = True) -> np.ndarray:
    """The path's colour for pressing forces (N): viridis over 0..PATH_FORCE_MAX_N. (n, 3) uint8"""
    f = np.atleast_1d(np.asarray(f_env_n, dtype=float))
    if not in_contact:
        return np.tile(np.array(PATH_IDLE_RGB, dtype=np.uint8), (f.size, 1))
    x = np.clip(np.nan_to_num(f) / PATH_FORCE_MAX_N, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    stops = np.arange(len(_VIRIDIS))
    rgb = np.stack([np.interp(x, stops, _VIRIDIS[:, c]) for c in range(3)], axis=1)
    return np.round(rgb).astype(np.uint8)


def _quat_z_to(direction: np.ndarray) -> np.ndarray:
    """The rotation (w, x, y, z) that turns +z onto `direction` (viser's cylinders run along z)."""
    d = direction / np.linalg.norm(direction)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s = float(np.linalg.norm(axis))
    if s < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0]) if d[2] > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    angle = float(np.arctan2(s, d[2]))
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis / s])


class PathRing:
    """The pad's recent path as a fixed number of line segments, each coloured by the pressing
    force where it was drawn; the oldest segment is overwritten first. Unused segments have zero
    length (invisible). The ring is cut in chunks of `chunk` segments, one scene node each, and
    remembers which chunks changed since `take_dirty`."""

    def __init__(self, n: int = PATH_SEGMENTS, chunk: int = PATH_CHUNK) -> None:
        if n % chunk:
            raise ValueError(f"the ring's {n} segments must be whole chunks of {chunk}")
        self.chunk = chunk
        self.points = np.zeros((n, 2, 3), dtype=np.float32)  # (n, 2, 3) world, m
        self.colors = np.zeros((n, 2, 3), dtype=np.uint8)  # (n, 2, 3)
        self.added = 0
        self._last: np.ndarray | None = None
        self._dirty: set[int] = set()

    @property
    def chunks(self) -> int:
        return len(self.points) // self.chunk

    def take_dirty(self) -> list[int]:
        """The chunks changed since the last call (and forget them)."""
        out, self._dirty = sorted(self._dirty), set()
        return out

    def add(self, pos_m: np.ndarray, f_env_n: float, in_contact: bool) -> bool:
        """The pad is at `pos_m` now; True if a segment was added."""
        p = np.array(pos_m, dtype=np.float32)
        p[2] += PATH_LIFT_M
        if not np.all(np.isfinite(p)):
            return False
        if self._last is None:
            self.points[:] = p  # every segment collapsed onto the first point: nothing shows
            self._last = p
            self._dirty = set(range(self.chunks))
            return False
        step = float(np.linalg.norm(p - self._last))
        if step < PATH_STEP_M:
            return False
        last, self._last = self._last, p
        if step > PATH_JUMP_M:
            return False
        i = self.added % len(self.points)
        self.points[i] = (last, p)
        self.colors[i] = force_rgb(f_env_n, in_contact)[0]
        self._dirty.add(i // self.chunk)
        self.added += 1
        return True


class SceneSource(Protocol):
    """What the view reads of the cell: the link to the cell process (app/cellproc/link.py)."""

    @property
    def info(self) -> CellInfo: ...

    @property
    def snapshot(self) -> Snapshot | None: ...

    def latest_scene(self) -> SceneView | None: ...


class Viewer:
    def __init__(self, loop: SceneSource, host: str, port: int) -> None:
        import viser
        from viser import _messages

        self.loop = loop
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = int(self.server.get_port())  # viser moves to the next port if this one is taken
        # viser opens a public tunnel (share.viser.studio) for any client that asks for one; the
        # proxy never forwards that request and this port is loopback only, but no path may be
        # left that publishes the cell: the handler goes, and the client's button with it.
        self.server._websock_server.unregister_handler(_messages.ShareUrlRequest)
        self.server.gui.configure_theme(show_share_button=False)
        self.server.gui.add_markdown(LEGEND)
        self._frame_camera(np.asarray(loop.info.workpiece_origin_m, dtype=float))
        self._frames: dict[str, tuple[int, Any]] = {}  # body index, frame
        self._arm: Any = None
        self._arm_index: list[int] = []
        self._handle_index = 0
        self._ink: Any = None
        self._ink_stamp = -1.0
        self._f_h: Any = None
        self._f_env: Any = None
        self._path_nodes: list[Any] = []
        self.path = PathRing()
        self._path_stamp = 0.0
        self._label: Any = None
        self.updates = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._built = False

    def _frame_camera(self, workpiece: np.ndarray) -> None:
        """Every new browser opens on the whole cell: the arm's base at the origin and the
        workpiece, seen from the front right and above (also where "Reset View" returns)."""
        look_at = np.array([0.5 * workpiece[0], 0.5 * workpiece[1], 0.2])
        cam = self.server.initial_camera
        cam.look_at = look_at
        cam.position = look_at + np.array([1.1, -1.3, 0.85])
        cam.fov = np.deg2rad(50.0)

    def _build(self, scene: Any) -> None:
        s = self.server.scene
        origin = np.asarray(scene.workpiece_origin, dtype=float)
        names = list(scene.body_names)
        s.add_box(
            "/cell/table",
            color=(190, 190, 190),
            dimensions=(1.2, 1.2, 0.01),
            position=(0.3, 0.0, -0.005),
        )
        s.add_box(
            "/cell/workpiece",
            color=(245, 245, 245),
            dimensions=(0.4, 0.4, origin[2]),
            position=origin - np.array([0.0, 0.0, origin[2] / 2]),
        )
        s.add_cylinder(
            "/cell/robot/base",
            radius=0.075,
            height=0.08,
            color=(90, 90, 100),
            position=(0.0, 0.0, 0.04),
        )
        self._arm_index = [names.index(n) for n in ARM_BODIES if n in names]
        self._arm = s.add_line_segments(
            "/cell/robot/arm",
            points=self._arm_points(scene),
            colors=(120, 125, 135),
            thickness=0.05,
        )
        for name in TOOL_BODIES:
            self._frames[name] = (
                names.index(name),
                s.add_frame(f"/cell/robot/{name}", show_axes=False),
            )
        self._handle_index = names.index("handle")
        s.add_cylinder(
            "/cell/robot/polisher/housing",
            radius=HOUSING["radius"],
            height=HOUSING["height"],
            color=(26, 89, 153),
            position=(0.0, 0.0, HOUSING["z"]),
        )
        s.add_cylinder(
            "/cell/robot/polisher/pad",
            radius=PAD["radius"],
            height=PAD["height"],
            color=(60, 60, 60),
            position=(0.0, 0.0, PAD["z"]),
        )
        a, b = (np.array(p) for p in GRIP_FROM_TO)
        s.add_cylinder(
            "/cell/robot/handle/grip",
            radius=GRIP_RADIUS_M,
            height=float(np.linalg.norm(b - a)),
            color=(204, 77, 26),
            position=(a + b) / 2,
            wxyz=_quat_z_to(b - a),
        )
        pts = np.column_stack([scene.ink_xy, np.full(len(scene.ink_xy), 0.0005)])
        self._ink = s.add_point_cloud(
            "/cell/ink",
            points=(pts + origin).astype(np.float32),
            colors=np.zeros((len(pts), 3), dtype=np.uint8),
            point_size=0.002,
            precision="float32",
        )
        c = self.path.chunk
        self._path_nodes = [
            s.add_line_segments(
                f"/cell/path/{k:02d}",
                points=self.path.points[k * c : (k + 1) * c],
                colors=self.path.colors[k * c : (k + 1) * c],
                thickness=0.004,
            )
            for k in range(self.path.chunks)
        ]
        still = np.zeros((1, 2, 3), dtype=np.float32)
        self._f_h, self._f_env = (
            s.add_arrows(
                f"/cell/forces/{name}",
                still,
                rgb,
                shaft_radius=0.003,
                head_radius=0.008,
                head_length=0.015,
                visible=False,
            )
            for name, rgb in (("f_h", F_H_RGB), ("f_env", F_ENV_RGB))
        )
        self._label = s.add_label("/cell/status", "starting", position=(0.2, -0.2, 0.3))
        self._built = True

    def _arm_points(self, scene: Any) -> np.ndarray:
        joints = np.asarray(scene.xpos, dtype=np.float32)[self._arm_index]
        return np.stack([joints[:-1], joints[1:]], axis=1)  # (n - 1, 2, 3)

    @staticmethod
    def _arrow(handle: Any, start: np.ndarray, force: np.ndarray) -> None:
        f = np.nan_to_num(np.asarray(force, dtype=float))
        show = float(np.linalg.norm(f)) >= ARROW_MIN_N
        if show:
            handle.points = np.array([[start, start + FORCE_SCALE_M_PER_N * f]], dtype=np.float32)
        handle.visible = show

    def update(self) -> bool:
        snap = self.loop.snapshot
        if snap is None:
            return False
        scene = self.loop.latest_scene()
        if scene is None:
            return False
        if not self._built:
            self._build(scene)
        self.path.add(snap.pos_m, snap.f_env_n, snap.in_contact)
        now = time.monotonic()
        with self.server.atomic():
            self._arm.points = self._arm_points(scene)
            for i, frame in self._frames.values():
                frame.position = scene.xpos[i]
                frame.wxyz = scene.xquat[i]
            if scene.t_s - self._ink_stamp > INK_SEND_S:
                self._ink_stamp = scene.t_s
                left = np.clip(scene.ink_left, 0.0, 1.0)
                shade = (255 * (1.0 - left)).astype(np.uint8)
                self._ink.colors = np.stack([shade, shade, shade], axis=1)
            # viser sends a node's arrays whole: only the chunks that changed, at most every
            # PATH_SEND_S (about one chunk, ~1 kB).
            if now - self._path_stamp >= PATH_SEND_S:
                self._path_stamp = now
                c = self.path.chunk
                for k in self.path.take_dirty():
                    self._path_nodes[k].points = self.path.points[k * c : (k + 1) * c].copy()
                    self._path_nodes[k].colors = self.path.colors[k * c : (k + 1) * c].copy()
            self._arrow(self._f_h, scene.xpos[self._handle_index], snap.f_h)
            self._arrow(self._f_env, snap.pos_m, snap.f_env)
            self._label.text = (
                f"{snap.mode.name.lower()} {snap.phase.name.lower()}  "
                f"F_env,n {snap.f_env_n:5.1f} N  ink {snap.ink_removed * 100:4.1f} %"
            )
        self.updates += 1
        return True

    @property
    def frame_names(self) -> frozenset[str]:
        """The scene's moving body frames (empty until the first update builds them)."""
        return frozenset(self._frames)

    def frame_position(self, name: str) -> np.ndarray:
        """Where the view shows a body's frame now (world, m)."""
        return np.array(self._frames[name][1].position, dtype=float)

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
