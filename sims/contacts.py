"""Arm-link penetrations of the shelf geometry (jit/vmap-able, one world at a time).

In the physics the robot's links are visual only (`sims.mjcf`: contacts are explicit pairs, and
only the hand capsule and the fingertips collide with the two boards of the bottle's level), so
an arm that drives its wrist or forearm through a board goes on as if nothing were there. The
paper's failures include the wrist hitting the upper shelf; this module measures such hits
geometrically from the kinematic state, for evaluation:

```python
from sims import contacts
c = contacts.shelf_contacts(env, state.data, state.layout)   # data after kinematics / a step
c.count            # arm bodies inside some shelf geometry deeper than `tol`
c.upper_board      # some arm geom is inside the board above the bottle's level
c.max_depth        # deepest penetration (m); <= 0: clear
contacts.arm_parts(env).body_names   # the bodies behind c.bodies
```

Arm = every drawn geom (groups 0-2) of the bodies from `link0` down to the fingers, tested in
its own shape: capsules and spheres exactly (the minimum of the box's signed distance along the
capsule's segment, a convex function, by ternary search; depth = how deep the deepest point
reaches), boxes exactly (separating axes of two oriented boxes: the depth is the smallest
overlap over the 15 axes), cylinders by separating axes with the cylinder's support function
(rim-edge axes sampled every 7.5 deg: the overlap can be overestimated by < 0.1 mm for the
4 cm wrist cylinder, a real overlap is never missed). Checked against MuJoCo C's
`mj_geomDistance` and a brute-force support-function search (tests/test_sims_contacts.py).
Shelf = the drawn boards and side walls of every cabinet, as posed in `data` (the environment's
geometry), classed as the bottle's level board, the board above it, or other.

`data` must hold geom poses (`mjx.kinematics`, `mjx.forward` or a step). After `env.step` they
are those MJX computed at the start of the last substep (4 ms before the state's qpos), which is
negligible here.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sims import world

PENETRATION_TOL = 0.002  # m: shallower overlaps are not counted (soft contacts sink ~1 mm)
_TERNARY_ITERS = 30  # (2/3)^30 of a <= 0.3 m segment: < 2 um


class ArmParts(NamedTuple):
    """Static geom tables of one env (Python/numpy; built once per env)."""

    body_names: tuple[str, ...]  # the arm bodies, in the order of ShelfContacts.bodies
    geom_body: np.ndarray  # (G,) index into body_names of each arm geom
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


@functools.lru_cache(maxsize=None)
def arm_parts(env) -> ArmParts:
    """The arm's drawn geoms and the shelf's boxes of `env`'s model (cached per env)."""
    m = env.mj_model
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
    variants = getattr(env, "_tables", {}).get("geom_size")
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
        capsule_geoms=f(caps, 0).astype(np.int32), capsule_rows=f(caps, 1).astype(np.int32),
        capsule_half=f(caps, 2).astype(np.float32), capsule_radius=f(caps, 3).astype(np.float32),
        box_geoms=f(boxes, 0).astype(np.int32), box_rows=f(boxes, 1).astype(np.int32),
        box_half=np.stack(f(boxes, 2)).astype(np.float32).reshape(-1, 3),
        cylinder_geoms=f(cyls, 0).astype(np.int32), cylinder_rows=f(cyls, 1).astype(np.int32),
        cylinder_half=f(cyls, 2).astype(np.float32), cylinder_radius=f(cyls, 3).astype(np.float32),
        shelf_geoms=np.asarray(shelf, np.int32), shelf_half=m.geom_size[shelf].astype(np.float32),
        shelf_cabinet=np.asarray(cab, np.int32), shelf_board=np.asarray(board, np.int32),
    )


def _box_sd(p, c, rot, half):
    """Signed distance from point p to the box (centre c, rotation rot whose columns are the
    box axes, half sizes half): negative inside."""
    q = jnp.abs(rot.T @ (p - c)) - half
    return jnp.sqrt(jnp.sum(jnp.maximum(q, 0.0) ** 2)) + jnp.minimum(q.max(), 0.0)


def capsule_box_depth(a, b, radius, c, rot, half):
    """Penetration of a capsule (segment a-b, radius) into a box (m): radius minus the box's
    smallest signed distance along the segment, i.e. how deep the capsule's deepest point
    reaches (<= 0: the distance between them, negated). The signed distance of a box is convex,
    so its minimum along the segment is found by ternary search."""
    f = lambda t: _box_sd(a + t * (b - a), c, rot, half)  # noqa: E731

    def shrink(_, bounds):
        lo, hi = bounds
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = f(m1) < f(m2)  # the minimum lies in [lo, m2]
        return jnp.where(left, lo, m1), jnp.where(left, m2, hi)

    lo, hi = jax.lax.fori_loop(0, _TERNARY_ITERS, shrink, (jnp.float32(0.0), jnp.float32(1.0)))
    return radius - jnp.minimum(jnp.minimum(f(0.0), f(1.0)), f((lo + hi) / 2))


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
_VERTEX_SIGNS = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float32)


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


def _all_pairs(fn, n_part_args):
    """fn(part args..., shelf args...) -> (n_parts, n_shelf) by two vmaps."""
    inner = jax.vmap(fn, in_axes=(None,) * n_part_args + (0, 0, 0))
    return jax.vmap(inner, in_axes=(0,) * n_part_args + (None, None, None))


def depths(env, data) -> jax.Array:
    """(n_arm_geoms, n_shelf_geoms) penetration depth of each arm geom into each shelf box (m)."""
    p = arm_parts(env)
    xpos, xmat = data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3)
    shelf = (xpos[p.shelf_geoms], xmat[p.shelf_geoms], jnp.asarray(p.shelf_half))
    half_axis = xmat[p.capsule_geoms][:, :, 2] * jnp.asarray(p.capsule_half)[:, None]
    centre = xpos[p.capsule_geoms]
    cap = _all_pairs(capsule_box_depth, 3)(centre - half_axis, centre + half_axis,
                                           jnp.asarray(p.capsule_radius), *shelf)
    box = _all_pairs(box_box_depth, 3)(xpos[p.box_geoms], xmat[p.box_geoms],
                                       jnp.asarray(p.box_half), *shelf)
    cyl = _all_pairs(cylinder_box_depth, 4)(xpos[p.cylinder_geoms], xmat[p.cylinder_geoms],
                                            jnp.asarray(p.cylinder_radius),
                                            jnp.asarray(p.cylinder_half), *shelf)
    out = jnp.zeros((len(p.geom_body), len(p.shelf_geoms)))
    out = out.at[p.capsule_rows].set(cap).at[p.box_rows].set(box)
    return out.at[p.cylinder_rows].set(cyl)


def shelf_contacts(env, data, layout, tol: float = PENETRATION_TOL) -> ShelfContacts:
    """Which arm bodies are inside the shelf's boards or walls, from one world's geom poses."""
    p = arm_parts(env)
    d = depths(env, data)  # (G, S)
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
