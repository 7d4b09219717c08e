"""The 3D view: the DARwIn-OP mirrored from the model's geometry, and the walking overlays.

Mirroring (after mjviser): the robot is drawn with a handful of *batched* meshes, one per geometry
primitive kind (unit box, unit sphere, unit cylinder scaled per instance; one capsule mesh per capsule
size, since a capsule cannot be scaled without distorting its caps). Each frame composes the body poses
with each geom's pose in its body and writes two arrays per batch — a few node updates per frame
however many geoms the model has, which keeps the websocket well under viser's ~60 messages/s.

Overlays (all in the world frame N, z up): planned footprints (left blue, right orange), the current
support polygon (convex hull of the feet in contact, thesis Eq. 1.1's domain), points with short trails
for the ZMP reference p_ref (Eq. 3.9), the planned cart-table ZMP (Eq. 2.11) and the measured centre of
pressure, the CoM path and its ground projection.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
import viser

from tuner import darwin, quaternion

TRAIL_SAMPLES = 40
"""Samples in each point trail (≈ 0.3 s at the 8 ms control tick); count."""
POLYGON_VERTICES = 8
"""Support-polygon vertices drawn (the simulator reports at most 8); count."""
FLOOR_LIFT = 0.0015
"""Overlays drawn this far above the floor so they do not z-fight with it; m."""

COLOR_LEFT = (52, 120, 246)
COLOR_RIGHT = (245, 130, 32)
COLOR_ZMP_REF = (110, 110, 110)
COLOR_ZMP_PLAN = (40, 170, 90)
COLOR_COP = (220, 40, 60)
COLOR_COM = (150, 60, 200)
COLOR_SUPPORT = (20, 20, 20)
COLOR_FALLEN = np.array((220, 40, 60), float)
FALLEN_TINT = 0.55
"""Share of COLOR_FALLEN mixed into the robot's colours after a fall; 0..1."""


Target = viser.ViserServer | viser.ClientHandle
"""Where nodes are added: every tab (the server) or one tab (a client)."""


@dataclass(frozen=True)
class _Batch:
    """One batched mesh: which geoms it draws and their per-instance scale."""

    handle: viser.BatchedMeshHandle
    geoms: np.ndarray
    """Indices into the flattened geom arrays; (m,) int."""


class RobotMirror:
    """The robot as batched meshes, posed from per-body world poses."""

    def __init__(self, target: Target, bodies: Sequence, root: str = "/robot") -> None:
        body_index, local_pos, local_quat, kinds, sizes, colors = [], [], [], [], [], []
        for b, body in enumerate(bodies):
            for g in body.geoms:
                body_index.append(b)
                local_pos.append(np.asarray(g.pos, float))
                local_quat.append(np.asarray(g.quat, float))
                kinds.append(g.kind)
                sizes.append(np.asarray(g.size, float))
                colors.append(np.clip(np.asarray(g.rgba[:3], float) * 255, 0, 255).astype(np.uint8))
        self.num_bodies = len(bodies)
        self._body_index = np.asarray(body_index, int)
        self._local_pos = np.asarray(local_pos, float).reshape(-1, 3)
        self._local_quat = np.asarray(local_quat, float).reshape(-1, 4)
        colors_arr = np.asarray(colors, np.uint8).reshape(-1, 3)
        sizes_arr = np.asarray(sizes, float).reshape(-1, 3)

        groups: dict[tuple, list[int]] = {}
        for i, (kind, size) in enumerate(zip(kinds, sizes_arr, strict=True)):
            key = (kind, round(size[0], 5), round(size[1], 5)) if kind == "capsule" else (kind,)
            groups.setdefault(key, []).append(i)

        ident_q = np.tile([1.0, 0, 0, 0], (self._local_pos.shape[0], 1))
        self._batches: list[_Batch] = []
        for n, (key, members) in enumerate(groups.items()):
            idx = np.asarray(members, int)
            mesh, scales = _unit_mesh(key, sizes_arr[idx])
            handle = target.scene.add_batched_meshes_simple(
                f"{root}/batch{n}_{key[0]}",
                vertices=mesh.vertices.astype(np.float32),
                faces=mesh.faces.astype(np.uint32),
                batched_wxyzs=ident_q[idx],
                batched_positions=self._local_pos[idx],
                batched_scales=scales,
                batched_colors=colors_arr[idx],
                lod="off",
                cast_shadow=True,
                receive_shadow=False,
            )
            self._batches.append(_Batch(handle, idx))
        self._colors = colors_arr
        self._tinted = False

    def set_tint(self, fallen: bool) -> None:
        """Tint the robot red after a fall (sent only when it changes)."""
        if fallen == self._tinted:
            return
        self._tinted = fallen
        colors = self._colors.astype(float)
        if fallen:
            colors = (1.0 - FALLEN_TINT) * colors + FALLEN_TINT * COLOR_FALLEN
        colors = np.clip(colors, 0, 255).astype(np.uint8)
        for batch in self._batches:
            batch.handle.batched_colors = colors[batch.geoms]

    def set_shadows(self, on: bool) -> None:
        for batch in self._batches:
            batch.handle.cast_shadow = on

    @property
    def num_handles(self) -> int:
        """Scene nodes written per frame (one per batch)."""
        return len(self._batches)

    def geom_poses(self, body_pos: np.ndarray, body_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions (G,3) and wxyz (G,4) of every geom from body poses (B,3), (B,4)."""
        bq = body_quat[self._body_index]
        pos = body_pos[self._body_index] + quaternion.rotate(bq, self._local_pos)
        return pos, quaternion.multiply(bq, self._local_quat)

    def set_pose(self, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
        """Move every batch to the bodies' world poses (call inside ``server.atomic()``)."""
        pos, quat = self.geom_poses(body_pos, body_quat)
        pos32 = pos.astype(np.float32)
        quat32 = quat.astype(np.float32)
        for batch in self._batches:
            batch.handle.batched_positions = pos32[batch.geoms]
            batch.handle.batched_wxyzs = quat32[batch.geoms]


def _unit_mesh(key: tuple, sizes: np.ndarray) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A mesh for one primitive kind and the per-instance (m,3) scales that size it (MuJoCo sizes)."""
    kind = key[0]
    if kind == "box":
        return trimesh.creation.box(extents=(1.0, 1.0, 1.0)), 2.0 * sizes
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=1.0), np.repeat(sizes[:, :1], 3, axis=1)
    if kind == "cylinder":
        return (
            trimesh.creation.cylinder(radius=1.0, height=1.0, sections=24),
            np.column_stack((sizes[:, 0], sizes[:, 0], 2.0 * sizes[:, 1])),
        )
    if kind == "capsule":
        radius, half_length = key[1], key[2]
        mesh = trimesh.creation.capsule(height=2.0 * half_length, radius=radius, count=(12, 12))
        return mesh, np.ones((sizes.shape[0], 3))
    raise ValueError(f"geom kind {kind!r} is not drawable; allowed: box, sphere, cylinder, capsule")


def foot_outline(x: float, y: float, side: int) -> np.ndarray:
    """Sole rectangle (4,2) of a foot whose ankle projects to (x, y); side +1 left, -1 right."""
    inner, outer = darwin.FOOT_INNER, darwin.FOOT_OUTER
    y_lo, y_hi = (y - inner, y + outer) if side > 0 else (y - outer, y + inner)
    return np.array(
        [
            (x - darwin.FOOT_BACK, y_lo),
            (x + darwin.FOOT_FRONT, y_lo),
            (x + darwin.FOOT_FRONT, y_hi),
            (x - darwin.FOOT_BACK, y_hi),
        ]
    )


def closed_segments(polygon_xy: np.ndarray, count: int, z: float = FLOOR_LIFT) -> np.ndarray:
    """(count, 2, 3) segments tracing a closed polygon; unused segments collapse onto a vertex."""
    segments = np.zeros((count, 2, 3))
    n = len(polygon_xy)
    if n == 0:
        segments[:, :, 2] = -1.0  # below the floor: invisible
        return segments
    pts = np.column_stack((polygon_xy, np.full(n, z)))
    m = min(n, count)
    segments[:m, 0] = pts[:m]
    segments[:m, 1] = pts[np.arange(1, m + 1) % n]
    segments[m:] = pts[0]
    return segments


def trail(points: np.ndarray, index: int, length: int = TRAIL_SAMPLES) -> np.ndarray:
    """The ``length`` samples of ``points`` (n,k) up to ``index``, padded with the first one."""
    start = max(0, index - length + 1)
    window = points[start : index + 1]
    if len(window) < length:
        window = np.concatenate((np.repeat(window[:1], length - len(window), axis=0), window))
    return window


def to_floor(xy: np.ndarray, z: float = FLOOR_LIFT) -> np.ndarray:
    """Lift ground-plane points (n,2) to (n,3) just above the floor."""
    return np.column_stack((xy, np.full(len(xy), z)))


@dataclass(frozen=True)
class Frame:
    """Everything drawn for one instant of the replay."""

    body_pos: np.ndarray
    """Body world positions (B,3); m."""
    body_quat: np.ndarray
    """Body world orientations (B,4) wxyz."""
    support_xy: np.ndarray
    """Support polygon vertices (m,2) in N; m."""
    zmp_ref_trail: np.ndarray
    """(TRAIL_SAMPLES,2) ZMP reference up to now; m."""
    zmp_plan_trail: np.ndarray
    """(TRAIL_SAMPLES,2) planned ZMP up to now; m."""
    cop_trail: np.ndarray
    """(TRAIL_SAMPLES,2) measured CoP up to now (empty in planned playback); m."""
    com: np.ndarray
    """CoM in N (3,); m."""
    fallen: bool = False
    """The simulated robot has fallen by now (it is drawn tinted)."""


class WalkScene:
    """What every tab's 3D view shares: the floor and the trial's static overlays (footprints, CoM path)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        server.scene.set_up_direction("+z")
        server.scene.add_grid(
            "/floor", width=3.0, height=1.5, cell_size=0.05, position=(0.6, 0.0, 0.0), section_size=0.25
        )
        self._footprints: viser.SceneNodeHandle | None = None
        self._com_path: list[viser.SceneNodeHandle] = []

    def set_walk(self, footprints: np.ndarray, com_path: np.ndarray) -> None:
        """Replace the static overlays of a trial: planned footprints (k,4) and CoM path (n,3)."""
        for handle in [self._footprints, *self._com_path]:
            if handle is not None:
                handle.remove()
        self._com_path = []
        self._footprints = None
        if len(footprints):
            outlines = [foot_outline(x, y, int(side)) for x, y, side, _ in footprints]
            points = np.concatenate([closed_segments(o, 4) for o in outlines])
            colors = np.concatenate(
                [
                    np.tile(np.array(COLOR_LEFT if side > 0 else COLOR_RIGHT, np.uint8), (4, 2, 1))
                    for side in footprints[:, 2]
                ]
            )
            self._footprints = self._server.scene.add_line_segments(
                "/overlay/footprints", points, colors, thickness=2.0, thickness_units="screen"
            )
        if len(com_path) >= 2:
            stride = max(1, len(com_path) // 400)
            path = com_path[::stride]
            ground = to_floor(path[:, :2])
            for name, pts in (("com_path", path), ("com_ground_path", ground)):
                segs = np.stack((pts[:-1], pts[1:]), axis=1)
                colors = np.tile(np.array(COLOR_COM, np.uint8), (len(segs), 2, 1))
                self._com_path.append(
                    self._server.scene.add_line_segments(
                        f"/overlay/{name}", segs, colors, thickness=1.5, thickness_units="screen"
                    )
                )


class TabScene:
    """What one tab's 3D view draws at its own replay time: the robot, the support polygon, the ZMP
    and CoP points with their trails, the CoM marker (and the lights its quality setting picks)."""

    def __init__(self, target: Target, bodies: Sequence) -> None:
        self._target = target
        self.robot = RobotMirror(target, bodies)
        seg_colors = np.tile(np.array(COLOR_SUPPORT, np.uint8), (POLYGON_VERTICES, 2, 1))
        self._support = target.scene.add_line_segments(
            "/tab/support_polygon",
            closed_segments(np.zeros((0, 2)), POLYGON_VERTICES),
            seg_colors,
            thickness=3.0,
            thickness_units="screen",
        )
        self._trails = {}
        self._markers = {}
        for key, color, size in (
            ("zmp_ref", COLOR_ZMP_REF, 0.006),
            ("zmp_plan", COLOR_ZMP_PLAN, 0.006),
            ("cop", COLOR_COP, 0.007),
        ):
            self._trails[key] = target.scene.add_point_cloud(
                f"/tab/{key}_trail",
                np.zeros((TRAIL_SAMPLES, 3), np.float32),
                color,
                point_size=size * 0.6,
                point_shape="circle",
                precision="float32",
                point_shading="flat",
            )
            self._markers[key] = target.scene.add_icosphere(
                f"/tab/{key}",
                radius=size,
                color=color,
                cast_shadow=False,
                receive_shadow=False,
            )
        self._com = target.scene.add_icosphere(
            "/tab/com", radius=0.01, color=COLOR_COM, cast_shadow=False, receive_shadow=False
        )
        self._com_shadow = target.scene.add_icosphere(
            "/tab/com_ground", radius=0.006, color=COLOR_COM, cast_shadow=False, receive_shadow=False
        )
        self._fill_light = target.scene.add_light_hemisphere(
            "/tab/fill_light", sky_color=(255, 255, 255), ground_color=(120, 120, 130), intensity=2.2
        )
        self.set_quality(full=False)

    def set_quality(self, full: bool) -> None:
        """Full = image-based lighting and shadows (a GPU draws them for free); fast = a hemisphere
        light, no shadows: with software WebGL (SwiftShader) this doubles the frame rate and halves the
        browser's input latency, measured on 2 cores (benchmarks/bench_ui.py)."""
        self._target.scene.configure_environment_map("warehouse" if full else None)
        self._target.scene.configure_default_lights(enabled=True, cast_shadow=full)
        self._fill_light.visible = not full
        self.robot.set_shadows(full)

    def show(self, frame: Frame) -> None:
        """Draw one instant (call from the one presenter thread, paced ≤ 60 Hz)."""
        with self._target.atomic():
            self.robot.set_pose(frame.body_pos, frame.body_quat)
            self.robot.set_tint(frame.fallen)
            self._support.points = closed_segments(frame.support_xy, POLYGON_VERTICES).astype(np.float32)
            for key, pts in (
                ("zmp_ref", frame.zmp_ref_trail),
                ("zmp_plan", frame.zmp_plan_trail),
                ("cop", frame.cop_trail),
            ):
                visible = len(pts) > 0
                self._markers[key].visible = visible
                self._trails[key].visible = visible
                if visible:
                    floor = to_floor(pts, 2 * FLOOR_LIFT)
                    self._trails[key].points = floor.astype(np.float32)
                    self._markers[key].position = floor[-1]
            self._com.position = frame.com
            self._com_shadow.position = (frame.com[0], frame.com[1], FLOOR_LIFT)
