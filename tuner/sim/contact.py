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

Per tick only the contact readout runs (:func:`read_contacts`, a handful of array operations); the
multibody ZMP, the support polygons (convex hull of the sole corners of the loaded feet) and the
signed distances are computed after the run, vectorised over all ticks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from tuner import darwin
from tuner.errors import TunerError

MAX_POLYGON_VERTICES = 8
"""Vertices of a padded support polygon: all sole corners of both feet."""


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
        foot_body=body_ids,
        pair_category=table.ravel(),
        pair_key=np.array([model.ngeom, 1]),
        cone_rows=cone_rows,
        sole_corners_in_foot=corners,
        mass=float(model.body_mass[robot_bodies].sum()),
        gravity=float(np.linalg.norm(model.opt.gravity)),
    )


@dataclass
class ContactReading:
    """One tick's contact readout (mutable scratch, reused by the run loop)."""

    cop: np.ndarray
    """(2,) centre of pressure on the floor, world; m (meaningful only if ``cop_valid``)."""
    cop_valid: bool = False
    """True if the floor carries a vertical load (> 1 % of the weight)."""
    foot_load: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """(2,) vertical floor force on the (left, right) foot; N."""
    foot_foot: bool = False
    """True if any left-leg geom touches any right-leg geom."""


def _normal_forces(model: mujoco.MjModel, data: mujoco.MjData, fcm: FootContactModel) -> np.ndarray:
    """Normal force of every contact, what ``mj_contactForce`` returns in its first element.

    Pyramidal cones (MuJoCo's default) store 2·(dim−1) edge forces whose sum is the normal force;
    with one condim for the whole model this is one fancy-indexed sum. Otherwise ask MuJoCo per contact.
    """
    if fcm.cone_rows:
        adr = data.contact.efc_address
        n, rows = len(adr), fcm.cone_rows
        if adr[-1] - adr[0] == rows * (n - 1):  # MuJoCo stores contact rows in contact order
            return data.efc_force[adr[0] : adr[0] + rows * n].reshape(n, rows).sum(axis=1)
        return data.efc_force[adr[:, None] + np.arange(rows)].sum(axis=1)
    f6 = np.zeros(6)
    out = np.zeros(data.ncon)
    for i in range(data.ncon):
        mujoco.mj_contactForce(model, data, i, f6)
        out[i] = f6[0]
    return out


def read_contacts(
    model: mujoco.MjModel, data: mujoco.MjData, fcm: FootContactModel, out: ContactReading
) -> ContactReading:
    """Fill ``out`` with the CoP (thesis Eq. 1.1), each foot's vertical load and the foot–foot flag.

    ``p = Σ p_i f_iz / Σ f_iz`` over the floor contacts; ``f_iz`` is the normal force times the normal's
    vertical component (the floor is flat, so the friction forces are horizontal and add nothing).
    """
    out.foot_load[:] = 0.0
    out.cop_valid = False
    out.foot_foot = False
    if data.ncon == 0:
        return out
    con = data.contact
    category = fcm.pair_category[con.geom @ fcm.pair_key]
    fz = _normal_forces(model, data, fcm) * np.abs(con.frame[:, 2])
    by_category = np.bincount(category, weights=fz, minlength=5)
    out.foot_load[:] = by_category[_FLOOR_LEFT : _FLOOR_RIGHT + 1]
    out.foot_foot = bool((category == _LEG_LEG).any())
    total = by_category[_FLOOR_LEFT] + by_category[_FLOOR_RIGHT] + by_category[_FLOOR_OTHER]
    if total > 0.01 * fcm.weight:
        out.cop[:] = (fz * _ON_FLOOR[category]) @ con.pos[:, :2] / total
        out.cop_valid = True
    return out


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
    neither foot carries load; the vertices are then zeros). A point is a hull vertex when some edge
    from it to another point leaves every point on its left (or on the edge): 8 points, 64 candidate
    edges, all ticks in one array expression.
    """
    k = corners_xy.shape[0]
    pts = corners_xy.reshape(k, 8, 2)
    valid = np.repeat(in_contact, 4, axis=1)  # (k, 8)
    edge = pts[:, None, :, :] - pts[:, :, None, :]  # (k, i, j, 2): p_j - p_i
    # cross[k, i, j, l] = (p_j - p_i) × (p_l - p_i)
    cross = edge[:, :, :, None, 0] * edge[:, :, None, :, 1] - edge[:, :, :, None, 1] * edge[:, :, None, :, 0]
    eps = 1e-9
    left_ok = (cross >= -eps) | ~valid[:, None, None, :]  # (k, i, j, l)
    length_ok = np.hypot(edge[..., 0], edge[..., 1]) > 1e-6
    edge_ok = left_ok.all(axis=3) & length_ok & valid[:, None, :] & valid[:, :, None]
    vertex = edge_ok.any(axis=2)  # (k, i)
    count = vertex.sum(axis=1)
    centre = (pts * vertex[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    angle = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    order = np.argsort(np.where(vertex, angle, np.inf), axis=1)
    poly = np.take_along_axis(pts, order[..., None], axis=1)
    slot = np.arange(MAX_POLYGON_VERTICES)[None, :]
    poly = np.where((slot < count[:, None])[..., None], poly, poly[:, :1, :])
    poly[count == 0] = 0.0
    return poly, count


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
