"""Arm-link penetrations of the shelf geometry (jit/vmap-able, one world at a time).

In the physics the robot's links are visual only (`sims.mjcf`: contacts are explicit pairs, and
only the hand capsule and the fingertips collide with the two boards of the bottle's level), so
an arm that drives its wrist or forearm through a board goes on as if nothing were there. The
paper's failures include the wrist hitting the upper shelf; this module measures such hits
geometrically from the kinematic state, for evaluation:

```python
from sims import contacts
c = contacts.shelf_contacts(env.contact_parts, state.data, state.layout)  # data after a step
c.count            # arm bodies inside some shelf geometry deeper than `tol`
c.upper_board      # some arm geom is inside the board above the bottle's level
c.max_depth        # deepest penetration (m); <= 0: clear
env.contact_parts.body_names   # the bodies behind c.bodies (contacts.arm_parts of the model)
```

Arm = every drawn geom (groups 0-2) of the bodies from `link0` down to the fingers, each in its
own shape, tested by separating axes with the shape's support function. Depth = the overlap
along the best axis, i.e. the smallest translation that separates the two; <= 0: apart by at
least that much. Exact for capsules and spheres (overlap and distance: every closest-feature
direction is a candidate axis) and for boxes (overlap: the 15 axes); cylinders sample their
rim-edge axes every 7.5 deg (overlap overestimated by < 0.1 mm for the 4 cm wrist cylinder; a
real overlap is never missed). Checked against MuJoCo C's `mj_geomDistance`
(tests/test_sims_contacts.py).
Shelf = the drawn boards and side walls of every cabinet, as posed in `data` (the environment's
geometry), classed as the bottle's level board, the board above it, or other.

`data` must hold geom poses (`mjx.kinematics`, `mjx.forward` or a step). After `env.step` they
are those MJX computed at the start of the last substep (4 ms before the state's qpos), which is
negligible here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sims import world

PENETRATION_TOL = 0.002  # m: shallower overlaps are not counted (soft contacts sink ~1 mm)
_VERTEX_SIGNS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float32)


class ArmParts(NamedTuple):
    """Static geom tables of one env (Python/numpy; built once per env)."""

    body_names: tuple[str, ...]  # the arm bodies, in the order of ShelfContacts.bodies
    geom_body: np.ndarray  # (G,) index into body_names of each arm geom
    geom_ids: np.ndarray  # (G,) the arm geoms (rows of `depths`)
    geom_bound: np.ndarray  # (G,) radius of a sphere about each geom's centre that holds it
    capsule_geoms: np.ndarray  # (Gc,) geom ids of the capsules and spheres
    capsule_rows: np.ndarray  # (Gc,) their rows among the arm geoms
    capsule_half: np.ndarray  # (Gc,) segment half-length along the geom's z (0: sphere)
    capsule_radius: np.ndarray  # (Gc,)
    box_geoms: np.ndarray  # (Gb,)
    box_rows: np.ndarray  # (Gb,)
    box_half: np.ndarray  # (Gb, 3)
    cylinder_geoms: np.ndarray  # (Gy,)
    cylinder_rows: np.ndarray  # (Gy,)
    cylinder_half: np.ndarray  # (Gy,) half length along the geom's z
    cylinder_radius: np.ndarray  # (Gy,)
    shelf_geoms: np.ndarray  # (S,) the boards and walls
    shelf_half: np.ndarray  # (S, 3)
    shelf_cabinet: np.ndarray  # (S,) int
    shelf_board: np.ndarray  # (S,) int: board index k (its top is level k's), -1 for walls


class ShelfContacts(NamedTuple):
    bodies: jax.Array  # (n_bodies,) bool: the arm body penetrates some shelf geometry > tol
    support_board: jax.Array  # bool: an arm geom is inside the bottle's level board (> tol)
    upper_board: jax.Array  # bool: ... inside the board above the bottle's level
    other: jax.Array  # bool: ... inside another board or a side wall
    max_depth: jax.Array  # f32: the deepest overlap over arm geoms x shelf geoms (m; <= 0: clear)

    @property
    def count(self) -> jax.Array:
        """How many arm bodies penetrate the shelf (int32)."""
        return self.bodies.sum(-1, dtype=jnp.int32)

    @property
    def any(self) -> jax.Array:
        return self.bodies.any(-1)


def arm_parts(m: mujoco.MjModel, variant_geom_size=None) -> ArmParts:
    """The arm's drawn geoms and the shelf's boxes of the model `m` (the env builds them once:
    `env.contact_parts`). `variant_geom_size` (variants, ngeom, 3): the geom sizes of every
    model variant, which must agree on the arm's geoms."""
    name = lambda obj, i: mujoco.mj_id2name(m, obj, int(i)) or ""  # noqa: E731
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link0")
    if root < 0:
        raise ValueError("sims.contacts: the model has no body 'link0' (the arm's base)")
    in_arm = np.zeros(m.nbody, bool)
    for b in range(m.nbody):  # bodies are numbered parents first
        in_arm[b] = b == root or (b > 0 and in_arm[m.body_parentid[b]])
    arm_bodies = np.flatnonzero(in_arm)
    geoms = [g for g in range(m.ngeom) if in_arm[m.geom_bodyid[g]] and m.geom_group[g] <= 2]
    G = mujoco.mjtGeom
    caps, boxes, cyls = [], [], []
    for row, g in enumerate(geoms):
        t, s = int(m.geom_type[g]), m.geom_size[g]
        if t == G.mjGEOM_CAPSULE:
            caps.append((g, row, s[1], s[0]))
        elif t == G.mjGEOM_SPHERE:
            caps.append((g, row, 0.0, s[0]))
        elif t == G.mjGEOM_BOX:
            boxes.append((g, row, s[:3]))
        elif t == G.mjGEOM_CYLINDER:
            cyls.append((g, row, s[1], s[0]))
        else:
            raise ValueError(f"sims.contacts: arm geom {g} ({name(mujoco.mjtObj.mjOBJ_GEOM, g)!r}) "
                             f"of type {t} is not a capsule, sphere, box or cylinder")
    variants = variant_geom_size
    if variants is not None and not np.allclose(np.asarray(variants)[:, geoms], m.geom_size[geoms]):
        raise ValueError("sims.contacts: arm geom sizes differ between model variants")
    shelf, cab, board = [], [], []
    for g in range(m.ngeom):
        n = name(mujoco.mjtObj.mjOBJ_GEOM, g)
        parts = n.split("_")
        if len(parts) == 3 and parts[0] in ("board", "wall"):
            if m.geom_type[g] != G.mjGEOM_BOX:
                raise ValueError(f"sims.contacts: shelf geom {n!r} is not a box")
            shelf.append(g)
            cab.append(int(parts[1]))
            board.append(int(parts[2]) if parts[0] == "board" else -1)
    expected = world.N_CABINETS * (world.N_LEVELS + 1 + 2)
    if len(shelf) != expected:
        raise ValueError(f"sims.contacts: found {len(shelf)} board_*/wall_* geoms, expected {expected}")
    body_index = {int(b): i for i, b in enumerate(arm_bodies)}
    f = lambda rows, k: np.asarray([r[k] for r in rows])  # noqa: E731
    return ArmParts(
        body_names=tuple(name(mujoco.mjtObj.mjOBJ_BODY, b) for b in arm_bodies),
        geom_body=np.asarray([body_index[int(m.geom_bodyid[g])] for g in geoms], np.int32),
        geom_ids=np.asarray(geoms, np.int32),
        geom_bound=np.asarray([_bound(int(m.geom_type[g]), m.geom_size[g]) for g in geoms], np.float32),
        capsule_geoms=f(caps, 0).astype(np.int32), capsule_rows=f(caps, 1).astype(np.int32),
        capsule_half=f(caps, 2).astype(np.float32), capsule_radius=f(caps, 3).astype(np.float32),
        box_geoms=f(boxes, 0).astype(np.int32), box_rows=f(boxes, 1).astype(np.int32),
        box_half=np.stack(f(boxes, 2)).astype(np.float32).reshape(-1, 3),
        cylinder_geoms=f(cyls, 0).astype(np.int32), cylinder_rows=f(cyls, 1).astype(np.int32),
        cylinder_half=f(cyls, 2).astype(np.float32), cylinder_radius=f(cyls, 3).astype(np.float32),
        shelf_geoms=np.asarray(shelf, np.int32), shelf_half=m.geom_size[shelf].astype(np.float32),
        shelf_cabinet=np.asarray(cab, np.int32), shelf_board=np.asarray(board, np.int32),
    )


def capsule_box_depth(a, b, radius, c, rot, half):
    """Overlap of a capsule (segment a-b, radius) and an oriented box by separating axes (m;
    <= 0: their distance, negated). Axes: the box's faces, segment x box edges, the radial
    directions from the segment to the box's vertices, and each endpoint's direction from its
    closest point on the box: every closest-feature pair of a segment and a box, so the
    distance is exact, and the overlap is the smallest translation that separates them."""
    seg = b - a
    half_len = 0.5 * jnp.linalg.norm(seg)
    z = seg / jnp.maximum(2.0 * half_len, 1e-9)  # (0 for a sphere: those axes drop out)
    verts = c + (_VERTEX_SIGNS * half) @ rot.T
    rel = verts - a
    radial = rel - (rel @ z)[:, None] * z
    closest = lambda p: c + rot @ jnp.clip(rot.T @ (p - c), -half, half)  # noqa: E731
    axes = jnp.concatenate([rot.T, jnp.cross(z, rot.T), radial,
                            (a - closest(a))[None], (b - closest(b))[None]])

    def extent(u):
        return half_len * jnp.abs(u @ z) + radius + _box_extent(u, rot, half)

    return _sat(axes, extent, c - 0.5 * (a + b))


def _sat(axes, extent, offset):
    """Separating-axis overlap: min over the (normalised) candidate axes of the two shapes'
    half extents along the axis minus their centres' distance along it."""
    norm = jnp.linalg.norm(axes, axis=-1)
    u = axes / jnp.maximum(norm, 1e-6)[:, None]
    overlap = extent(u) - jnp.abs(u @ offset)
    return jnp.where(norm > 1e-6, overlap, jnp.inf).min()  # parallel edges give no axis


def _box_extent(u, rot, half):
    return jnp.abs(u @ rot) @ half


def box_box_depth(c1, r1, h1, c2, r2, h2):
    """Overlap of two oriented boxes (m; <= 0: separated by at least that much): the smallest
    overlap over the 3 + 3 face normals and the 9 edge cross products (exact)."""
    axes = jnp.concatenate([r1.T, r2.T, jnp.cross(r1.T[:, None], r2.T[None]).reshape(9, 3)])
    return _sat(axes, lambda u: _box_extent(u, r1, h1) + _box_extent(u, r2, h2), c2 - c1)


_RIM_ANGLES = 24  # rim-edge axes every 7.5 deg: the overlap is overestimated by < r (1 - cos 3.75 deg)


def cylinder_box_depth(c1, r1, radius, half_len, c2, r2, h2):
    """Overlap of a cylinder (centre c1, rotation r1 with its axis as column 2) and an oriented
    box by separating axes, with the cylinder's exact support function (m; <= 0: separated).
    Axes: the box's faces, the cylinder's axis, axis x box edges, the radial directions to the
    box's vertices, each vertex to its nearest rim point, and box edge x rim tangent at
    `_RIM_ANGLES` angles. A missed axis can only overestimate the overlap, never miss one."""
    z = r1[:, 2]
    verts = c2 + (_VERTEX_SIGNS * h2) @ r2.T  # (8, 3)
    rel = verts - c1
    radial = rel - (rel @ z)[:, None] * z
    radial_unit = radial / jnp.maximum(jnp.linalg.norm(radial, axis=-1, keepdims=True), 1e-9)
    rim_lo = c1 - half_len * z + radius * radial_unit
    rim_hi = c1 + half_len * z + radius * radial_unit
    theta = np.linspace(0.0, np.pi, _RIM_ANGLES, endpoint=False, dtype=np.float32)
    tangents = np.cos(theta)[:, None] * r1[:, 1] - np.sin(theta)[:, None] * r1[:, 0]  # (K, 3)
    axes = jnp.concatenate([r2.T, z[None], jnp.cross(z, r2.T), radial, verts - rim_lo, verts - rim_hi,
                            jnp.cross(r2.T[:, None], tangents[None]).reshape(-1, 3)])

    def extent(u):
        uz = u @ z
        cyl = half_len * jnp.abs(uz) + radius * jnp.sqrt(jnp.maximum(1.0 - uz ** 2, 0.0))
        return cyl + _box_extent(u, r2, h2)

    return _sat(axes, extent, c2 - c1)


def _bound(geom_type: int, size) -> float:
    G = mujoco.mjtGeom
    if geom_type == G.mjGEOM_SPHERE:
        return float(size[0])
    if geom_type == G.mjGEOM_CAPSULE:
        return float(size[0] + size[1])
    if geom_type == G.mjGEOM_CYLINDER:
        return float(np.hypot(size[0], size[1]))
    return float(np.linalg.norm(size[:3]))  # box


def _box_sd(p, c, rot, half):
    """Signed distance from point p to a box (centre c, rotation rot, half sizes): < 0 inside."""
    q = jnp.abs(rot.T @ (p - c)) - half
    return jnp.sqrt(jnp.sum(jnp.maximum(q, 0.0) ** 2)) + jnp.minimum(q.max(), 0.0)


def _pairs(fn, n_part_args):
    """fn(part args..., shelf args...) over (n_parts, K) pairs: parts (n, ...), shelf (n, K, ...)."""
    inner = jax.vmap(fn, in_axes=(None,) * n_part_args + (0, 0, 0))
    return jax.vmap(inner)


# Each arm geom is tested exactly against the CANDIDATES shelf boxes nearest to its bounding
# sphere (a geom touches at most a board, a wall and the next board at once); for the others the
# bounding sphere's clearance stands in (an upper bound on their depth, <= 0 unless more than
# CANDIDATES boxes reach into the sphere). On CPU (64 worlds) 14 ms per call instead of 134 ms
# for all pairs, ~1/5 of an env.step.
CANDIDATES = 4


def depths(p: ArmParts, data) -> jax.Array:
    """(n_arm_geoms, n_shelf_geoms) overlap of each arm geom with each shelf box (m; <= 0: apart
    by at least that much): exact for the CANDIDATES boxes nearest to each geom, a bounding-sphere
    bound for the rest."""
    xpos, xmat = data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3)
    sc, sr, sh = xpos[p.shelf_geoms], xmat[p.shelf_geoms], jnp.asarray(p.shelf_half)
    centre = xpos[p.geom_ids]
    sphere_sd = jax.vmap(jax.vmap(_box_sd, (None, 0, 0, 0)), (0, None, None, None))(centre, sc, sr, sh)
    bound = sphere_sd - jnp.asarray(p.geom_bound)[:, None]  # (G, S): clearance of the bounding sphere
    _, near = jax.lax.top_k(-bound, min(CANDIDATES, len(p.shelf_geoms)))  # (G, K)

    def shelf(rows):
        k = near[rows]
        return sc[k], sr[k], sh[k]

    half_axis = xmat[p.capsule_geoms][:, :, 2] * jnp.asarray(p.capsule_half)[:, None]
    cc = xpos[p.capsule_geoms]
    cap = _pairs(capsule_box_depth, 3)(cc - half_axis, cc + half_axis, jnp.asarray(p.capsule_radius),
                                       *shelf(p.capsule_rows))
    box = _pairs(box_box_depth, 3)(xpos[p.box_geoms], xmat[p.box_geoms], jnp.asarray(p.box_half),
                                   *shelf(p.box_rows))
    cyl = _pairs(cylinder_box_depth, 4)(xpos[p.cylinder_geoms], xmat[p.cylinder_geoms],
                                        jnp.asarray(p.cylinder_radius), jnp.asarray(p.cylinder_half),
                                        *shelf(p.cylinder_rows))
    out = -bound
    for rows, value in ((p.capsule_rows, cap), (p.box_rows, box), (p.cylinder_rows, cyl)):
        out = out.at[np.asarray(rows)[:, None], near[rows]].set(value)
    return out


def shelf_contacts(p: ArmParts, data, layout, tol: float = PENETRATION_TOL) -> ShelfContacts:
    """Which arm bodies are inside the shelf's boards or walls, from one world's geom poses."""
    d = depths(p, data)  # (G, S)
    hit = d > tol
    same_cabinet = jnp.asarray(p.shelf_cabinet) == layout.cabinet
    board = jnp.asarray(p.shelf_board)
    support = same_cabinet & (board == layout.level)
    upper = same_cabinet & (board == layout.level + 1)
    geom_hit = hit.any(-1)
    bodies = jax.ops.segment_max(geom_hit.astype(jnp.int32), jnp.asarray(p.geom_body),
                                 num_segments=len(p.body_names)) > 0
    return ShelfContacts(bodies, (hit & support).any(), (hit & upper).any(),
                         (hit & ~support & ~upper).any(), d.max())
