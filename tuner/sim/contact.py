"""Foot–floor contact: centre of pressure (thesis Eq. 1.1), multibody ZMP (App. A.2), support polygon.

Two independent measurements of the same point are taken every control tick:

* the **centre of pressure** from the contact normal forces the MuJoCo solver applied between the floor
  and the robot, ``p = Σ p_i f_iz / Σ f_iz`` (thesis Eq. 1.1) — what pressure sensors in the soles
  would read;
* the **multibody ZMP** from the rates of change of the robot's linear and angular momentum (thesis
  App. A.2, Eq. A.17/A.18), from the whole-body momentum MuJoCo sums over every body's mass and
  inertia (``mj_subtreeVel``), differentiated over the ticks. It never looks at a contact force, so
  on a flat floor with only foot contacts its agreement with the CoP (Newton–Euler) checks the
  contact readout (frames, signs, contact points) and the dynamics at once.

  Note: Eq. A.18 as printed has the wrong sign on ``L̇_x``: from A.15 with ``τ_zmp,x = 0``,
  ``p_y = (M g y + p_z Ṗ_y + L̇_x) / (M g + Ṗ_z)``. We use the equivalent wrench form: with ``N`` the moment
  of the ground reaction ``R`` about the world origin, ``p_x = −N_y / R_z`` and ``p_y = N_x / R_z``.

Per tick the run only copies MuJoCo's contact arrays (:meth:`ContactLog.record`); the contact
readout, the multibody ZMP, the support polygons (convex hull of the sole corners of the loaded
feet) and the signed distances are computed after the run, vectorised over all ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tuner import darwin
from tuner.errors import TunerError

MAX_POLYGON_VERTICES = 8
"""Vertices of a padded support polygon: all sole corners of both feet."""
_CONTACTS_PER_TICK = 8
"""Contacts per tick the :class:`ContactLog` makes room for at first (both soles flat: 8); count."""


class ContactModelError(TunerError):
    """The MuJoCo model lacks what the contact readout needs (a floor geom, two feet with sole boxes)."""


@dataclass(frozen=True)
class FootContactModel:
    """Index tables resolved once per model so the per-tick readout is pure array indexing."""

    floor_geom: int
    """Geom id of the floor plane; dimensionless index."""
    foot_body: tuple[int, int]
    """Body ids of the (left, right) feet; dimensionless indices."""
    pair_category: np.ndarray
    """(ngeom²,) category of a contact between geoms g1, g2 at ``g1 * ngeom + g2`` (floor–left foot,
    floor–right foot, floor–other, left leg–right leg, none); dimensionless."""
    pair_key: np.ndarray
    """(2,) ``(ngeom, 1)``: ``geom_pair @ pair_key`` indexes :attr:`pair_category`; dimensionless."""
    cone_rows: int
    """efc rows per contact when every contact has the same pyramidal cone (else 0: ask MuJoCo); count."""
    sole_corners_in_foot: np.ndarray
    """(2, 4, 3) sole corners (left, right) in their foot body's frame, counter-clockwise from above; m."""
    mass: float
    """Total mass of the robot; kg."""
    gravity: float
    """Magnitude of the model's gravity; m/s²."""

    @property
    def weight(self) -> float:
        """The robot's weight; N."""
        return self.mass * self.gravity


def _leg_geoms(model: mujoco.MjModel, foot_body: int) -> list[int]:
    """Geoms on the foot's leg: the chain from the foot up to (not including) the body holding both hips."""
    chain = [foot_body]
    parent = int(model.body_parentid[foot_body])
    while parent != 0 and model.body_rootid[parent] != parent:
        chain.append(parent)
        parent = int(model.body_parentid[parent])
    return [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in chain]


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ContactModelError(
            f"the model has no {kind.name[6:].lower()} named {name!r} (tuner.darwin names it)"
        )
    return int(i)


# Pair categories of the contact lookup table.
_NONE, _FLOOR_LEFT, _FLOOR_RIGHT, _FLOOR_OTHER, _LEG_LEG = range(5)
_CATEGORIES = 5
_ON_FLOOR = np.array([0.0, 1.0, 1.0, 1.0, 0.0])
"""1 for the categories whose contact presses on the floor (they make the CoP)."""


def foot_contact_model(model: mujoco.MjModel) -> FootContactModel:
    """Resolve the floor, the feet, their legs' geoms and the sole corners (names from :mod:`tuner.darwin`).

    Sole corners come from the sole boxes' bottom faces, so the support polygon follows the model,
    not a copy of its numbers.
    """
    floor = _id(model, mujoco.mjtObj.mjOBJ_GEOM, darwin.FLOOR_GEOM)
    sides = ("left", "right")
    body_ids = tuple(_id(model, mujoco.mjtObj.mjOBJ_BODY, darwin.FOOT_BODIES[s]) for s in sides)
    sole_ids = [_id(model, mujoco.mjtObj.mjOBJ_GEOM, darwin.SOLE_GEOMS[s]) for s in sides]
    geom_leg = np.full(model.ngeom, -1, dtype=np.int64)
    corners = np.zeros((2, 4, 3))
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)  # CCW seen from above
    for side, (bid, g) in enumerate(zip(body_ids, sole_ids, strict=True)):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            raise ContactModelError(f"the sole geom {darwin.SOLE_GEOMS[sides[side]]!r} must be a box")
        geom_leg[_leg_geoms(model, bid)] = side
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        half = model.geom_size[g]
        local = np.column_stack([signs[:, 0] * half[0], signs[:, 1] * half[1], np.full(4, -half[2])])
        corners[side] = model.geom_pos[g] + local @ rot.reshape(3, 3).T
    # One lookup gives the category of a contact from its geom pair (either order).
    table = np.full((model.ngeom, model.ngeom), _NONE, dtype=np.int64)
    table[floor, :] = _FLOOR_OTHER
    for side, bid in enumerate(body_ids):
        table[floor, model.geom_bodyid == bid] = _FLOOR_LEFT + side
    left, right = geom_leg == 0, geom_leg == 1
    table[np.ix_(left, right)] = _LEG_LEG
    table = np.maximum(table, table.T)
    cone_rows = 0
    condim = set(model.geom_condim.tolist())
    if model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and len(condim) == 1:
        dim = condim.pop()
        cone_rows = 2 * (dim - 1) if dim > 1 else 1
    robot_bodies = slice(1, model.nbody)
    return FootContactModel(
        floor_geom=floor,
        foot_body=(body_ids[0], body_ids[1]),
        pair_category=table.ravel(),
        pair_key=np.array([model.ngeom, 1]),
        cone_rows=cone_rows,
        sole_corners_in_foot=corners,
        mass=float(model.body_mass[robot_bodies].sum()),
        gravity=float(np.linalg.norm(model.opt.gravity)),
    )


@dataclass(frozen=True, eq=False)
class ContactReadings:
    """The contact readout of every tick of a run (k ticks)."""

    cop: np.ndarray
    """(k, 2) centre of pressure on the floor, world; m (zeros where not ``cop_valid``)."""
    cop_valid: np.ndarray
    """(k,) bool: the floor carries a vertical load (> 1 % of the weight)."""
    foot_load: np.ndarray
    """(k, 2) vertical floor force on the (left, right) foot; N."""
    foot_foot: np.ndarray
    """(k,) bool: some left-leg geom touches some right-leg geom."""


class ContactLog:
    """The contacts of every control tick, copied out of MjData during a run and read out afterwards.

    Per tick :meth:`record` only copies MuJoCo's contact arrays (geom pairs, normals, points, the
    solver's contact forces) into preallocated buffers: the per-tick Python work is what bounds the
    run's speed (``benchmarks/bench_sim.py``). :meth:`readings` then computes the CoP (thesis
    Eq. 1.1), the foot loads and the foot–foot flag of all ticks at once, with the same arithmetic, in
    the same order, as a per-tick readout would.
    """

    def __init__(self, model: mujoco.MjModel, fcm: FootContactModel, ticks: int) -> None:
        """Buffers for ``ticks`` ticks (contact buffers grow when a tick brings more than planned)."""
        self._model = model
        self._fcm = fcm
        # Force values stored per contact: the pyramid's edge forces, or (other cones) the normal force.
        self._rows = max(fcm.cone_rows, 1)
        self._row_offsets = np.arange(self._rows)
        self._f6 = np.zeros(6)
        self._count = np.zeros(ticks, dtype=np.int64)
        self._ticks = 0  # ticks recorded so far
        self._used = 0  # contacts recorded so far (the used length of the buffers below)
        self._geom = np.zeros((0, 2), dtype=np.int32)
        self._normal_z = np.zeros(0)
        self._pos = np.zeros((0, 3))
        self._force = np.zeros(0)
        self._grow(_CONTACTS_PER_TICK * ticks)

    def _grow(self, capacity: int) -> None:
        """Reallocate the contact buffers for ``capacity`` contacts, keeping the recorded ones."""
        n, rows = self._used, self._rows
        geom = np.zeros((capacity, 2), dtype=np.int32)
        normal_z = np.zeros(capacity)
        pos = np.zeros((capacity, 3))
        force = np.zeros(capacity * rows)
        geom[:n], normal_z[:n], pos[:n] = self._geom[:n], self._normal_z[:n], self._pos[:n]
        force[: n * rows] = self._force[: n * rows]
        self._geom, self._normal_z, self._pos, self._force = geom, normal_z, pos, force

    def record(self, data: mujoco.MjData) -> None:
        """Append this tick's contacts (call once per control tick, after the tick's physics steps)."""
        k = self._ticks
        self._ticks = k + 1
        n = data.ncon
        if n == 0:
            return
        a = self._used
        b = a + n
        if b > len(self._normal_z):
            self._grow(2 * b)
        self._count[k] = n
        self._used = b
        con = data.contact
        self._geom[a:b] = con.geom
        self._normal_z[a:b] = con.frame[:, 2]
        self._pos[a:b] = con.pos
        rows = self._rows
        force = self._force
        if self._fcm.cone_rows:
            # Pyramidal cones: 2·(dim−1) edge forces per contact, whose sum is the normal force.
            adr = con.efc_address
            first = adr[0]
            if adr[-1] - first == rows * (n - 1):  # MuJoCo stores contact rows in contact order
                force[rows * a : rows * b] = data.efc_force[first : first + rows * n]
            else:
                force[rows * a : rows * b] = data.efc_force[adr[:, None] + self._row_offsets].ravel()
        else:
            f6 = self._f6
            for i in range(n):
                mujoco.mj_contactForce(self._model, data, i, f6)
                force[a + i] = f6[0]

    def readings(self) -> ContactReadings:
        """CoP, foot loads and foot–foot flag of every recorded tick.

        ``p = Σ p_i f_iz / Σ f_iz`` over the floor contacts; ``f_iz`` is the normal force times the
        normal's vertical component (the floor is flat, so the friction forces are horizontal and add
        nothing).
        """
        k, n, fcm = self._ticks, self._used, self._fcm
        count = self._count[:k]
        category = fcm.pair_category[self._geom[:n] @ fcm.pair_key]
        normal = self._force[: n * self._rows].reshape(n, self._rows).sum(axis=1)
        fz = normal * np.abs(self._normal_z[:n])
        tick = np.repeat(np.arange(k), count)
        by_category = np.bincount(tick * _CATEGORIES + category, weights=fz, minlength=_CATEGORIES * k)
        by_category = by_category.reshape(k, _CATEGORIES)
        foot_foot = np.bincount(tick, weights=category == _LEG_LEG, minlength=k) > 0
        total = by_category[:, _FLOOR_LEFT] + by_category[:, _FLOOR_RIGHT] + by_category[:, _FLOOR_OTHER]
        cop_valid = total > 0.01 * fcm.weight
        cop = np.zeros((k, 2))
        on_floor = fz * _ON_FLOOR[category]
        end = np.cumsum(count)
        start = end - count
        # Per tick, the dot product of its floor loads with its contact points; ticks with the same
        # number of contacts go in one stacked product (the same sums, in the same order).
        for n_tick in np.unique(count[cop_valid]).tolist():
            ticks = np.flatnonzero(cop_valid & (count == n_tick))
            idx = start[ticks, None] + np.arange(n_tick)
            cop[ticks] = (on_floor[idx][:, None, :] @ self._pos[idx][..., :2])[:, 0] / total[ticks, None]
        return ContactReadings(
            cop=cop,
            cop_valid=cop_valid,
            foot_load=by_category[:, _FLOOR_LEFT : _FLOOR_RIGHT + 1].copy(),
            foot_foot=foot_foot,
        )


def multibody_zmp(
    t: np.ndarray, com: np.ndarray, linvel: np.ndarray, angmom: np.ndarray, mass: float, gravity: float
) -> tuple[np.ndarray, np.ndarray]:
    """ZMP on the floor (z = 0) from the momentum of the whole robot, thesis App. A.2, for all ticks.

    ``com``, ``linvel`` (k, 3) are the CoM and its velocity, ``angmom`` (k, 3) the angular momentum
    about the CoM (MuJoCo's ``subtree_*`` of the root). P = M ċ, L = L_c + c × P about the origin; Ṗ and
    L̇ by central differences over the ticks. The ground reaction is R = Ṗ − M g and its moment about
    the origin N = L̇ − c × M g (A.12, A.13); on the floor τ_x = τ_y = 0 gives p_x = −N_y / R_z and
    p_y = N_x / R_z, i.e. A.17 and A.18 with p_z = 0 (and the sign of L̇_x in A.18 corrected).
    Returns (k, 2) ZMP and (k,) validity (R_z above 1 % of the weight; elsewhere the CoM's ground
    projection is returned, never NaN).
    """
    k = len(t)
    zmp = com[:, :2].copy()
    valid = np.zeros(k, dtype=bool)
    if k < 3:
        return zmp, valid
    p = mass * linvel
    ang = angmom + np.cross(com, p)
    p_dot = np.gradient(p, t, axis=0)
    l_dot = np.gradient(ang, t, axis=0)
    weight = mass * gravity
    r_z = p_dot[:, 2] + weight
    n_x = l_dot[:, 0] + weight * com[:, 1]
    n_y = l_dot[:, 1] - weight * com[:, 0]
    valid = r_z > 0.01 * weight
    safe = np.where(valid, r_z, 1.0)
    zmp[valid, 0] = (-n_y / safe)[valid]
    zmp[valid, 1] = (n_x / safe)[valid]
    return zmp, valid


def sole_corners_in_world(foot_pos: np.ndarray, foot_rot: np.ndarray, fcm: FootContactModel) -> np.ndarray:
    """(k, 2, 4, 3) sole corners, world, from the feet's positions (k, 2, 3) and rotations (k, 2, 3, 3); m."""
    return foot_pos[:, :, None, :] + np.einsum("kfij,fcj->kfci", foot_rot, fcm.sole_corners_in_foot)


def support_polygons(corners_xy: np.ndarray, in_contact: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of the sole corners of the feet in contact, for every tick at once.

    ``corners_xy`` (k, 2, 4, 2), ``in_contact`` (k, 2) bool. Returns vertices (k, 8, 2) counter-clockwise
    and padded with the first vertex (so the ring closes on itself), and the vertex count (k,) (0 when
    neither foot carries load; the vertices are then zeros). The ticks on both feet take the hull of
    eight points, those on one foot the hull of that foot's four (eight times less work than eight
    points of which four are ignored, with the same vertices in the same order).
    """
    k = corners_xy.shape[0]
    poly = np.zeros((k, MAX_POLYGON_VERTICES, 2))
    count = np.zeros(k, dtype=np.int64)
    both = in_contact[:, 0] & in_contact[:, 1]
    one = in_contact[:, 0] ^ in_contact[:, 1]
    for rows, pts in (
        (both, corners_xy[both].reshape(-1, 8, 2)),
        (one, corners_xy[one, in_contact[one, 1].astype(np.int64)]),
    ):
        hull, n = _convex_hulls(pts)
        m = hull.shape[1]
        poly[rows, :m] = hull
        poly[rows, m:] = hull[:, :1]
        count[rows] = n
    poly[count == 0] = 0.0  # no foot loaded, or degenerate soles (all corners in one point)
    return poly, count


def _convex_hulls(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hulls of ``pts`` (k, m, 2): vertices (k, m, 2) counter-clockwise, padded with the first.

    A point is a hull vertex when some edge from it to another point leaves every point on its left
    (or on the edge): m² candidate edges against m points, all ticks in one array expression.
    """
    m = pts.shape[1]
    # Ticks on the last axis: every operation below then runs over long contiguous rows.
    x, y = np.ascontiguousarray(pts[..., 0].T), np.ascontiguousarray(pts[..., 1].T)  # (m, k)
    ex, ey = x[None, :, :] - x[:, None, :], y[None, :, :] - y[:, None, :]  # (i, j, k): p_j - p_i
    eps = 1e-9
    # cross[j, l, k] = (p_j - p_i) × (p_l - p_i) for one i at a time (small temporaries stay in cache)
    left_of = np.stack(
        [
            (ex[i, :, None] * ey[i, None, :] - ey[i, :, None] * ex[i, None, :] >= -eps).all(axis=1)
            for i in range(m)
        ]
    )  # (i, j, k): every point is left of (or on) the edge i -> j
    edge_ok = left_of & (ex * ex + ey * ey > 1e-12)  # and the edge is longer than 1 µm
    vertex = edge_ok.any(axis=1).T  # (k, i)
    count = vertex.sum(axis=1)
    centre = (pts * vertex[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    angle = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    order = np.argsort(np.where(vertex, angle, np.inf), axis=1)
    hull = np.take_along_axis(pts, order[..., None], axis=1)
    hull = np.where((np.arange(m)[None, :] < count[:, None])[..., None], hull, hull[:, :1, :])
    return hull, count


def signed_distance_to_polygon(point: np.ndarray, poly: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Signed distance of ``point`` (k, 2) to the edge of the convex polygon (k, 8, 2) (+ inside); m.

    Inside, the distance to the nearest edge line; outside, minus the distance to the nearest edge
    segment. NaN where the polygon has fewer than 3 vertices (no area to be inside of).
    """
    k = point.shape[0]
    slot = np.arange(MAX_POLYGON_VERTICES)
    nxt = np.where(slot[None, :] + 1 < count[:, None], slot[None, :] + 1, 0)
    a = poly
    b = np.take_along_axis(poly, nxt[..., None], axis=1)
    e = b - a
    w = point[:, None, :] - a
    length2 = (e**2).sum(axis=2)
    edge_valid = (slot[None, :] < count[:, None]) & (length2 > 1e-12)
    safe_len2 = np.where(edge_valid, length2, 1.0)
    t = np.clip((w * e).sum(axis=2) / safe_len2, 0.0, 1.0)
    seg_dist = np.hypot(w[..., 0] - t * e[..., 0], w[..., 1] - t * e[..., 1])
    cross = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
    inside = np.all(np.where(edge_valid, cross >= 0.0, True), axis=1)
    dist = np.where(edge_valid, seg_dist, np.inf).min(axis=1)
    out = np.where(inside, dist, -dist)
    out[count < 3] = np.nan
    return out.reshape(k)
