"""On-device cameras: ray casting against the scene's MuJoCo primitives, in pure JAX.

One primary ray per pixel through the pixel centre, analytic float32 intersections with planes,
spheres, capsules, ellipsoids, cylinders and boxes, Lambertian shading (ambient + a headlight + a
fixed key light from above) with a small headlight highlight and a checker on planes. No shadows.

Cost is kept proportional to the geoms a pixel can see, not to all geoms in the model:
  1. per camera, every geom's oriented bounding box is projected to an exact screen rectangle
     (the hull of its 8 projected corners);
  2. the image is cut into `tile` x `tile` pixel tiles; per tile and per primitive type the
     `budget` geoms whose rectangle overlaps the tile are kept, nearest first (`lax.top_k` on the
     nearest corner depth). A type with no more geoms than its budget skips the selection.
  3. each pixel tests only its tile's candidates, type by type (one static code path per type,
     no per-pixel type switch), keeps the nearest hit, and shades it.
If more than `budget` geoms of one type overlap a tile, the farthest are dropped there;
`tile_load` reports the worst case so a scene can size its budgets (see the notes in
ARCHITECTURE.md). Budgets equal to the type counts give the exact, exhaustive render.

Conventions (MuJoCo's): a camera looks along -z of its frame, +y is image up, `fovy` is the
vertical field of view in degrees, the horizontal one follows from the aspect ratio. Image row 0
is the top. Depth is the z-depth (distance along the optical axis, metres), inf where nothing is
hit.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxact._files import atomic_target

TYPES = ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box")
_MJ_TYPE = {
    "plane": mujoco.mjtGeom.mjGEOM_PLANE,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "box": mujoco.mjtGeom.mjGEOM_BOX,
}
# Candidates per tile and type. Planes are never culled (they are usually few and everywhere).
DEFAULT_BUDGET = {"plane": 0, "sphere": 4, "capsule": 8, "ellipsoid": 4, "cylinder": 12, "box": 12}
DEFAULT_TILE = 8

BACKGROUND = (0.62, 0.66, 0.72)
AMBIENT = 0.30
HEADLIGHT = 0.45  # directional light along the camera's view axis (MuJoCo's headlight)
KEY_LIGHT = 0.35
KEY_LIGHT_DIR = (0.25, -0.35, 1.0)  # world frame, towards the light
SPECULAR = 0.12
SHININESS = 24.0
CHECKER = 0.5  # metres per square on planes
CHECKER_DARK = 0.82
MUJOCO_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)

_NEAR = 1e-3  # metres of z-depth; hits and boxes nearer than this are clipped
_TINY = 1e-12
# Candidate slots per iteration of the hit-search loop; None = per backend: 8 on GPU (H100, 64²,
# 4096 worlds: 662k frames/s vs 617k at 1, benchmarks/RESULTS.md), 1 on CPU (no gain there).
_SCAN_UNROLL = None
_CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32
)
# Box edges as corner pairs: corners whose index differs in one bit (one sign) share an edge.
_EDGES = np.array([(i, i | bit) for bit in (1, 2, 4) for i in range(8) if not i & bit], np.int32)


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Scene:
    """Static description of what is drawn: geom indices grouped by primitive type.

    All fields are Python ints/tuples (no array leaves), so `jit` specialises on them and the
    geometry itself (poses, sizes, colours) is read from the MJX model/data at call time.
    """

    ngeom: int
    ids: tuple[tuple[int, ...], ...]  # per TYPES entry, the rendered geoms of that type
    budget: tuple[int, ...]  # per TYPES entry, candidates per tile (0 = all)
    tile: int
    material_geoms: tuple[int, ...] = ()  # geoms with a material (colour may come from it)
    material_ids: tuple[int, ...] = ()

    def of(self, kind: str) -> tuple[int, ...]:
        return self.ids[TYPES.index(kind)]

    @property
    def num_rendered(self) -> int:
        return sum(len(i) for i in self.ids)


def make_scene(
    mj_model: mujoco.MjModel,
    groups: Sequence[int] = (0, 1, 2),
    *,
    tile: int = DEFAULT_TILE,
    budget: dict[str, int] | None = None,
) -> Scene:
    """Select the geoms to draw (those whose `group` is in `groups`) and group them by type.

    `budget` overrides DEFAULT_BUDGET per type (0 or >= the type's count = no culling).
    Raises ValueError for a drawn geom of a type the renderer cannot draw (mesh, hfield, sdf):
    move such geoms to a hidden group (3+) and add a primitive visual geom instead.
    """
    groups = tuple(int(g) for g in groups)
    if tile < 1:
        raise ValueError(f"make_scene: tile must be a positive pixel count, got {tile}")
    budgets = dict(DEFAULT_BUDGET)
    for kind, k in (budget or {}).items():
        if kind not in budgets:
            raise ValueError(f"make_scene: unknown geom type {kind!r} in budget; expected {TYPES}")
        if int(k) < 0:
            raise ValueError(f"make_scene: budget for {kind!r} must be >= 0, got {k}")
        budgets[kind] = int(k)
    by_type: dict[str, list[int]] = {kind: [] for kind in TYPES}
    mj_to_kind = {int(v): k for k, v in _MJ_TYPE.items()}
    for g in range(mj_model.ngeom):
        if int(mj_model.geom_group[g]) not in groups:
            continue
        kind = mj_to_kind.get(int(mj_model.geom_type[g]))
        if kind is None:
            name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
            tname = mujoco.mjtGeom(int(mj_model.geom_type[g])).name
            raise ValueError(
                f"make_scene: geom {name!r} (id {g}, group {int(mj_model.geom_group[g])}) has type "
                f"{tname}, which the renderer cannot draw; expected one of {TYPES}. Put it in a "
                f"group outside {groups} or draw it with a primitive visual geom."
            )
        by_type[kind].append(g)
    ids = tuple(tuple(by_type[kind]) for kind in TYPES)
    budget_t = tuple(
        0 if budgets[kind] == 0 or budgets[kind] >= len(by_type[kind]) else budgets[kind]
        for kind in TYPES
    )
    drawn = [g for kind_ids in ids for g in kind_ids]
    mat = [(g, int(mj_model.geom_matid[g])) for g in drawn if int(mj_model.geom_matid[g]) >= 0]
    return Scene(
        ngeom=int(mj_model.ngeom),
        ids=ids,
        budget=budget_t,
        tile=int(tile),
        material_geoms=tuple(g for g, _ in mat),
        material_ids=tuple(m for _, m in mat),
    )


# --------------------------------------------------------------------------------------------
# Camera rays and screen-space culling


def _pixel_coords(height: int, width: int, tile: int, fovy_deg):
    """Image-plane coordinates (u right, v up, at depth 1) of the pixel centres, tile-padded."""
    tan_half = jnp.tan(0.5 * jnp.deg2rad(fovy_deg))
    nty, ntx = -(-height // tile), -(-width // tile)
    cols = jnp.arange(ntx * tile, dtype=jnp.float32)
    rows = jnp.arange(nty * tile, dtype=jnp.float32)
    u = ((2.0 * cols + 1.0) / width - 1.0) * tan_half * (width / height)
    v = (1.0 - (2.0 * rows + 1.0) / height) * tan_half
    return u.reshape(ntx, tile), v.reshape(nty, tile)


def _half_extents(kind: str, size):
    """Local half-extents of a geom's bounding box (n, 3)."""
    s0, s1, s2 = size[:, 0], size[:, 1], size[:, 2]
    if kind == "sphere":
        return jnp.stack([s0, s0, s0], -1)
    if kind == "capsule":
        return jnp.stack([s0, s0, s1 + s0], -1)
    if kind == "cylinder":
        return jnp.stack([s0, s0, s1], -1)
    return jnp.stack([s0, s1, s2], -1)  # box, ellipsoid


def _screen_rects(kind, pos, rot, size, cam_pos, cam_mat):
    """Screen rectangle (u_lo, u_hi, v_lo, v_hi) and nearest depth of each geom's bounding box.

    The part of the box in front of the near plane is a convex polytope whose vertices are the
    corners in front plus the points where the 12 edges cross the near plane; the rectangle is
    the exact hull of their projections (empty, lo > hi, for a box wholly behind the camera).
    """
    corners = _CORNER_SIGNS[None] * _half_extents(kind, size)[:, None, :]  # (n, 8, 3)
    world = pos[:, None, :] + jnp.einsum("nij,nkj->nki", rot, corners)
    cam = jnp.einsum("ji,nkj->nki", cam_mat, world - cam_pos)  # camera frame
    depth = -cam[..., 2]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # (n, 12, 3)
    da, db = depth[:, _EDGES[:, 0]], depth[:, _EDGES[:, 1]]
    crosses = (da - _NEAR) * (db - _NEAR) < 0.0
    s = jnp.where(crosses, (_NEAR - da) / jnp.where(crosses, db - da, 1.0), 0.0)[..., None]
    on_near = a + s * (b - a)
    pts = jnp.concatenate([cam, on_near], axis=1)  # (n, 20, 3)
    pd = jnp.concatenate([jnp.maximum(depth, _NEAR), jnp.full(da.shape, _NEAR)], axis=1)
    ok = jnp.concatenate([depth >= _NEAR, crosses], axis=1)
    u, v = pts[..., 0] / pd, pts[..., 1] / pd
    inf = jnp.float32(jnp.inf)
    u_lo, u_hi = jnp.where(ok, u, inf).min(-1), jnp.where(ok, u, -inf).max(-1)
    v_lo, v_hi = jnp.where(ok, v, inf).min(-1), jnp.where(ok, v, -inf).max(-1)
    near = jnp.maximum(depth.min(-1), _NEAR)
    return u_lo, u_hi, v_lo, v_hi, near


def _tile_overlap(rects, u_tiles, v_tiles):
    """(nty, ntx, n) bool: geom rectangle overlaps the tile's span of pixel centres."""
    u_lo, u_hi, v_lo, v_hi, _ = rects
    ox = (u_lo[None] <= u_tiles[:, -1:]) & (u_hi[None] >= u_tiles[:, :1])  # (ntx, n)
    oy = (v_lo[None] <= v_tiles[:, :1]) & (v_hi[None] >= v_tiles[:, -1:])  # (nty, n); v falls
    return oy[:, None, :] & ox[None, :, :]


# --------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's frame. o: ray origin (per candidate), d: direction
# (per pixel), both unnormalised so that t is the camera z-depth. Misses give +inf.


def _nearest_positive(t0, t1):
    return jnp.where(t0 > _NEAR, t0, jnp.where(t1 > _NEAR, t1, jnp.inf))


def _hit_sphere(o, d, s):
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    c = o[0] * o[0] + o[1] * o[1] + o[2] * o[2] - s[0] * s[0]
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / a
    t = _nearest_positive((-b - sq) * inv_a, (-b + sq) * inv_a)
    return jnp.where(disc >= 0.0, t, jnp.inf)


def _hit_ellipsoid(o, d, s):
    o = (o[0] / s[0], o[1] / s[1], o[2] / s[2])
    d = (d[0] / s[0], d[1] / s[1], d[2] / s[2])
    return _hit_sphere(o, d, (jnp.ones_like(s[0]),))


def _infinite_cylinder(o, d, r):
    a = jnp.maximum(d[0] * d[0] + d[1] * d[1], _TINY)
    b = o[0] * d[0] + o[1] * d[1]
    c = o[0] * o[0] + o[1] * o[1] - r * r
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / a
    return disc, (-b - sq) * inv_a, (-b + sq) * inv_a


def _hit_capsule(o, d, s):
    r, h = s[0], s[1]
    disc, t_side, _ = _infinite_cylinder(o, d, r)
    z = o[2] + t_side * d[2]
    side = (jnp.abs(z) <= h) & (t_side > _NEAR)
    # Outside the body the ray can only enter through the cap on the side it arrived at.
    zc = jnp.where(z <= 0.0, -h, h)
    oc = (o[0], o[1], o[2] - zc)
    t_cap = _hit_sphere(oc, d, (r,))
    return jnp.where(disc >= 0.0, jnp.where(side, t_side, t_cap), jnp.inf)


def _hit_cylinder(o, d, s):
    r, h = s[0], s[1]
    disc, t_c0, t_c1 = _infinite_cylinder(o, d, r)
    dz = jnp.where(jnp.abs(d[2]) < _TINY, _TINY, d[2])
    inv = 1.0 / dz
    ta, tb = (-h - o[2]) * inv, (h - o[2]) * inv
    t_in = jnp.maximum(t_c0, jnp.minimum(ta, tb))
    t_out = jnp.minimum(t_c1, jnp.maximum(ta, tb))
    hit = (disc >= 0.0) & (t_in <= t_out) & (t_out > _NEAR)
    return jnp.where(hit, _nearest_positive(t_in, t_out), jnp.inf)


def _hit_box(o, d, s):
    t_in, t_out = -jnp.inf, jnp.inf
    for i in range(3):
        di = jnp.where(jnp.abs(d[i]) < _TINY, _TINY, d[i])
        inv = 1.0 / di
        ta, tb = (-s[i] - o[i]) * inv, (s[i] - o[i]) * inv
        t_in = jnp.maximum(t_in, jnp.minimum(ta, tb))
        t_out = jnp.minimum(t_out, jnp.maximum(ta, tb))
    hit = (t_in <= t_out) & (t_out > _NEAR)
    return jnp.where(hit, _nearest_positive(t_in, t_out), jnp.inf)


def _hit_plane(o, d, s):
    # One-sided, like MuJoCo: visible from its +z side; size 0 = infinite.
    dz = jnp.where(jnp.abs(d[2]) < _TINY, _TINY, d[2])
    t = -o[2] / dz
    x, y = o[0] + t * d[0], o[1] + t * d[1]
    inside = ((s[0] <= 0.0) | (jnp.abs(x) <= s[0])) & ((s[1] <= 0.0) | (jnp.abs(y) <= s[1]))
    return jnp.where((t > _NEAR) & (o[2] > 0.0) & inside, t, jnp.inf)


_HIT = {
    "plane": _hit_plane,
    "sphere": _hit_sphere,
    "capsule": _hit_capsule,
    "ellipsoid": _hit_ellipsoid,
    "cylinder": _hit_cylinder,
    "box": _hit_box,
}


def _local_normal(kind, p, s):
    """Outward normal (unnormalised) at the local hit point p."""
    px, py, pz = p
    zero, one = jnp.zeros_like(px), jnp.ones_like(px)
    if kind == "plane":
        return zero, zero, one
    if kind == "sphere":
        return px, py, pz
    if kind == "ellipsoid":
        return px / (s[0] * s[0]), py / (s[1] * s[1]), pz / (s[2] * s[2])
    if kind == "capsule":
        return px, py, pz - jnp.clip(pz, -s[1], s[1])
    if kind == "cylinder":
        cap = jnp.abs(s[1] - jnp.abs(pz)) < jnp.abs(s[0] - jnp.sqrt(px * px + py * py))
        return jnp.where(cap, zero, px), jnp.where(cap, zero, py), jnp.where(cap, jnp.sign(pz), zero)
    # box: the face whose plane the hit point is closest to
    e = [jnp.abs(s[i] - jnp.abs(p[i])) for i in range(3)]
    ax0 = (e[0] <= e[1]) & (e[0] <= e[2])
    ax1 = ~ax0 & (e[1] <= e[2])
    ax2 = ~ax0 & ~ax1
    return (
        jnp.where(ax0, jnp.sign(px), zero),
        jnp.where(ax1, jnp.sign(py), zero),
        jnp.where(ax2, jnp.sign(pz), zero),
    )


# --------------------------------------------------------------------------------------------
# Candidates per tile, the nearest hit per pixel over every type, then one shading pass.
#
# The per-pixel nearest-hit search is the hot loop (a few dozen candidate tests per pixel). Its
# loop carry is one int32 per pixel: the hit distance's float32 bits with the low `index_bits`
# replaced by the winner's index among the drawn geoms. Positive floats order like their bit
# patterns, so `min` over packed values is "nearest, ties to the lower index" and one 4-byte
# array round-trips memory per candidate slot (a distance + index pair would be 8 bytes, and a
# result per type would be merged afterwards). The truncated bits only decide between surfaces
# within 2^(index_bits - 23) relative depth of each other; the winner's depth is then recomputed
# exactly, so depth maps and shading see full float32 precision.

# Per-candidate parameter layout: M (9), camera position in the geom frame (3), size (3), rgb (3).
_P_RGB = slice(15, 18)
_NO_HIT = np.int32(np.iinfo(np.int32).max)


def _type_candidates(kind, ids, geom_xpos, geom_xmat, geom_size, geom_rgba, cam_pos, cam_mat,
                     u_tiles, v_tiles):
    """One type's geoms: (n, 18) ray parameters, (nty, ntx, n) tile overlap, (n,) nearest depth.

    Parameters: M = R^T C maps camera-frame directions into the geom frame, o = camera position
    in the geom frame (a pixel's local ray is o + t * M @ (u, v, -1)), then size and rgb.
    """
    idx = jnp.asarray(ids, jnp.int32)
    pos, rot = geom_xpos[idx], geom_xmat[idx]
    size, rgba = geom_size[idx], geom_rgba[idx]
    n = len(ids)
    m = jnp.einsum("nki,kj->nij", rot, cam_mat)
    o = jnp.einsum("nki,nk->ni", rot, cam_pos[None] - pos)
    params = jnp.concatenate([m.reshape(n, 9), o, size, rgba[:, :3]], -1)
    visible = rgba[:, 3] > 0.0  # MuJoCo does not draw alpha-0 geoms
    if kind == "plane":
        nty, ntx = v_tiles.shape[0], u_tiles.shape[0]
        return params, jnp.broadcast_to(visible, (nty, ntx, n)), jnp.zeros((n,), jnp.float32)
    rects = _screen_rects(kind, pos, rot, size, cam_pos, cam_mat)
    return params, _tile_overlap(rects, u_tiles, v_tiles) & visible, rects[4]


def _ray(u, v, c):
    """Geom-frame ray (origin, direction) and size from candidate parameters c (..., 18)."""
    mm = [c[..., i] for i in range(9)]
    d = tuple(u * mm[3 * i] + v * mm[3 * i + 1] - mm[3 * i + 2] for i in range(3))
    oo = tuple(c[..., 9 + i] for i in range(3))
    ss = tuple(c[..., 12 + i] for i in range(3))
    return oo, d, ss


def _nearest_hits(kind, best, params, slot_ids, valid, first_index, index_bits, u, v):
    """Fold one type's per-tile candidates into the packed per-pixel carry `best`."""
    hit, low = _HIT[kind], (1 << index_bits) - 1
    unroll = _SCAN_UNROLL or (8 if jax.default_backend() == "gpu" else 1)
    k = slot_ids.shape[2]
    pad = -k % unroll
    if pad:  # whole groups of `unroll` slots; padded slots are invalid
        slot_ids = jnp.pad(slot_ids, ((0, 0), (0, 0), (0, pad)))
        valid = jnp.pad(valid, ((0, 0), (0, 0), (0, pad)))

    def test_slot(best, s):
        g = slot_ids[:, :, s]  # (nty, ntx): candidate's type-local index
        ok = valid[:, :, s]
        oo, d, ss = _ray(u, v, params[g][:, :, None, None, :])
        t = hit(oo, d, ss)
        bits = jax.lax.bitcast_convert_type(t, jnp.int32)
        packed = (bits & ~low) | (g + first_index)[:, :, None, None]
        packed = jnp.where(ok[:, :, None, None] & (t < jnp.inf), packed, _NO_HIT)
        return jnp.minimum(best, packed)

    def group(i, best):
        for j in range(unroll):
            best = test_slot(best, i * unroll + j)
        return best

    # Run only as many slots as the busiest tile has valid candidates (top_k puts them first;
    # under vmap over worlds, the busiest tile of the batch): a budget sized for the worst
    # layout costs nothing where fewer geoms overlap. A loop, not an unrolled chain: unrolled,
    # XLA fuses the whole chain into each consumer (gather, normal, colour) and recomputes it
    # there, or materialises every candidate's divides/square roots (measured 4x slower on CPU).
    used = jnp.max(jnp.where(valid, jnp.arange(1, k + pad + 1, dtype=jnp.int32), 0))
    return jax.lax.fori_loop(0, (used + unroll - 1) // unroll, group, best)


def _winner_surface(kinds, kind_of, params, best, index_bits, u, v, full):
    """Exact depth, camera-frame normal (unnormalised) and colour of each pixel's winner."""
    low = (1 << index_bits) - 1
    hit_any = best != _NO_HIT
    g = jnp.where(hit_any, best & low, 0)
    win = params[g]  # (nty, ntx, T, T, 18)
    oo, d, ss = _ray(u, v, win)
    code = jnp.asarray(kind_of, jnp.int32)[g] if len(kinds) > 1 else None

    def per_kind(values):  # select the winner's own type's value
        out = values[kinds[0]]
        for k in kinds[1:]:
            out = jax.tree_util.tree_map(lambda a, b: jnp.where(code == TYPES.index(k), a, b),
                                         values[k], out)
        return out

    t = per_kind({k: _HIT[k](oo, d, ss) for k in kinds})
    # A grazing ray can miss in the recomputation by rounding: keep the search's distance.
    t_search = jax.lax.bitcast_convert_type(best & ~low, jnp.float32)
    t = jnp.where(hit_any, jnp.where(jnp.isfinite(t), t, t_search), jnp.inf)
    t_safe = jnp.where(hit_any, t, 0.0)
    p = tuple(oo[i] + t_safe * d[i] for i in range(3))
    nl = per_kind({k: tuple(jnp.broadcast_to(x, full) for x in _local_normal(k, p, ss))
                   for k in kinds})
    mm = [win[..., i] for i in range(9)]
    n_cam = tuple(mm[j] * nl[0] + mm[3 + j] * nl[1] + mm[6 + j] * nl[2] for j in range(3))
    rgb = win[..., _P_RGB]
    if "plane" in kinds:
        parity = (jnp.floor(p[0] / CHECKER) + jnp.floor(p[1] / CHECKER)) % 2.0
        dark = (parity > 0.5) if code is None else (parity > 0.5) & (code == TYPES.index("plane"))
        rgb = rgb * jnp.where(dark, CHECKER_DARK, 1.0)[..., None]
    return t, n_cam, rgb


# --------------------------------------------------------------------------------------------
# Public API


def render(scene: Scene, geom_xpos, geom_xmat, geom_size, geom_rgba, cam_pos, cam_mat,
           fovy_deg, height: int, width: int, *, return_depth: bool = False):
    """One camera of one world -> (H, W, 3) uint8 [and (H, W) float32 z-depth, inf = miss].

    geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3) or (ngeom, 9), geom_size (ngeom, 3),
    geom_rgba (ngeom, 4); cam_pos (3,), cam_mat (3, 3) (columns = camera axes in the world),
    fovy_deg scalar. height/width are static Python ints. jit/vmap-able.
    """
    height, width = int(height), int(width)
    if height < 1 or width < 1:
        raise ValueError(f"render: height and width must be positive, got {height}x{width}")
    f32 = jnp.float32
    geom_xpos = jnp.asarray(geom_xpos, f32)
    geom_xmat = jnp.asarray(geom_xmat, f32).reshape(-1, 3, 3)
    geom_size, geom_rgba = jnp.asarray(geom_size, f32), jnp.asarray(geom_rgba, f32)
    cam_pos = jnp.asarray(cam_pos, f32)
    cam_mat = jnp.asarray(cam_mat, f32).reshape(3, 3)
    if geom_xpos.shape[0] != scene.ngeom:
        raise ValueError(
            f"render: geom_xpos has {geom_xpos.shape[0]} geoms but the scene was built for "
            f"{scene.ngeom}"
        )
    tile = scene.tile
    u_tiles, v_tiles = _pixel_coords(height, width, tile, jnp.asarray(fovy_deg, f32))
    nty, ntx = v_tiles.shape[0], u_tiles.shape[0]
    full = (nty, ntx, tile, tile)
    # Pixel grid (nty, ntx, T, T): u varies along tile columns, v along tile rows.
    u = u_tiles[None, :, None, :]
    v = v_tiles[:, None, :, None]

    kinds = tuple(k for k, ids in zip(TYPES, scene.ids) if ids)
    index_bits = max(1, (scene.num_rendered - 1).bit_length())
    best = jnp.full(full, _NO_HIT, jnp.int32)
    all_params, kind_of, first = [], [], 0
    for kind, ids, budget in zip(TYPES, scene.ids, scene.budget):
        if not ids:
            continue
        params, overlap, near = _type_candidates(kind, ids, geom_xpos, geom_xmat, geom_size,
                                                 geom_rgba, cam_pos, cam_mat, u_tiles, v_tiles)
        if budget:
            top, slot_ids = jax.lax.top_k(jnp.where(overlap, -near, -jnp.inf), budget)
            valid = top > -jnp.inf  # (nty, ntx, K)
        else:
            slot_ids = jnp.broadcast_to(jnp.arange(len(ids), dtype=jnp.int32), overlap.shape)
            valid = overlap
        best = _nearest_hits(kind, best, params, slot_ids, valid, first, index_bits, u, v)
        all_params.append(params)
        kind_of += [TYPES.index(kind)] * len(ids)
        first += len(ids)

    if kinds:
        t, n, rgb = _winner_surface(kinds, np.array(kind_of), jnp.concatenate(all_params),
                                    best, index_bits, u, v, full)
    else:
        t = jnp.full(full, jnp.inf, f32)
        n = tuple(jnp.zeros(full, f32) for _ in range(3))
        rgb = jnp.zeros(full + (3,), f32)
    hit = jnp.isfinite(t)
    rgb = jnp.where(hit[..., None], rgb, jnp.asarray(BACKGROUND, f32))

    inv_n = jax.lax.rsqrt(jnp.maximum(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], _TINY))
    nx, ny, nz = n[0] * inv_n, n[1] * inv_n, n[2] * inv_n
    # Face the camera (the view ray is (u, v, -1)): back faces seen from inside get lit too.
    flip = jnp.where(nx * u + ny * v - nz > 0.0, -1.0, 1.0)
    nx, ny, nz = nx * flip, ny * flip, nz * flip
    key = jnp.asarray(KEY_LIGHT_DIR, f32)
    key = cam_mat.T @ (key / jnp.linalg.norm(key))  # to the camera frame
    lambert_key = jnp.maximum(nx * key[0] + ny * key[1] + nz * key[2], 0.0)
    lambert_head = jnp.maximum(nz, 0.0)
    # Blinn-Phong highlight of the headlight: half vector between (0,0,1) and the view vector.
    inv_len = jax.lax.rsqrt(u * u + v * v + 1.0)
    hx, hy, hz = -u * inv_len, -v * inv_len, 1.0 + inv_len
    inv_h = jax.lax.rsqrt(hx * hx + hy * hy + hz * hz)
    spec = jnp.maximum((nx * hx + ny * hy + nz * hz) * inv_h, 0.0) ** SHININESS
    light = AMBIENT + HEADLIGHT * lambert_head + KEY_LIGHT * lambert_key
    shaded = rgb * light[..., None] + (SPECULAR * spec)[..., None]
    color = jnp.where(hit[..., None], shaded, rgb)
    image = jnp.clip(jnp.round(color * 255.0), 0, 255).astype(jnp.uint8)

    def untile(x):  # (nty, ntx, T, T, ...) -> (H, W, ...)
        x = jnp.swapaxes(x, 1, 2).reshape((nty * tile, ntx * tile) + x.shape[4:])
        return x[:height, :width]

    if return_depth:
        return untile(image), untile(t)
    return untile(image)


def _effective_rgba(scene: Scene, mjx_model):
    """geom_rgba, with a material's colour where the geom keeps MuJoCo's default rgba."""
    rgba = jnp.asarray(mjx_model.geom_rgba, jnp.float32)
    if not scene.material_geoms:
        return rgba
    g = jnp.asarray(scene.material_geoms, jnp.int32)
    own = rgba[g]
    mat = jnp.asarray(mjx_model.mat_rgba, jnp.float32)[jnp.asarray(scene.material_ids, jnp.int32)]
    default = jnp.all(own == jnp.asarray(MUJOCO_DEFAULT_RGBA, jnp.float32), axis=-1)
    return rgba.at[g].set(jnp.where(default[:, None], mat, own))


def render_cameras(scene: Scene, mjx_model, mjx_data, cameras: tuple[int, ...], height: int,
                   width: int, *, return_depth: bool = False):
    """Render MuJoCo cameras `cameras` (ids) of one world -> (n_cam, H, W, 3) uint8.

    Poses come from mjx_data (geom_xpos/xmat, cam_xpos/xmat), sizes, colours and fovy from
    mjx_model, at call time. With return_depth, also (n_cam, H, W) float32 z-depth.
    vmap over worlds (data and/or model); cameras, height and width are static.
    """
    cameras = tuple(int(c) for c in cameras)
    ncam = int(mjx_model.ncam)
    bad = [c for c in cameras if not 0 <= c < ncam]
    if bad or not cameras:
        raise ValueError(f"render_cameras: camera ids {cameras} invalid for a model with {ncam} cameras")
    cam_ids = jnp.asarray(cameras, jnp.int32)
    rgba = _effective_rgba(scene, mjx_model)

    def one(cam_pos, cam_mat, fovy):
        return render(scene, mjx_data.geom_xpos, mjx_data.geom_xmat, mjx_model.geom_size, rgba,
                      cam_pos, cam_mat, fovy, height, width, return_depth=return_depth)

    cam_xmat = jnp.asarray(mjx_data.cam_xmat).reshape(-1, 3, 3)
    return jax.vmap(one)(mjx_data.cam_xpos[cam_ids], cam_xmat[cam_ids],
                         jnp.asarray(mjx_model.cam_fovy)[cam_ids])


def render_from(scene: Scene, mjx_model, mjx_data, cam_pos, cam_mat, fovy_deg, height: int,
                width: int):
    """One view of one world from a pose that is no MuJoCo camera (cam_pos (3,), cam_mat (3, 3)
    with the camera axes as columns) -> (H, W, 3) uint8; geoms as in `render_cameras`."""
    return render(scene, mjx_data.geom_xpos, mjx_data.geom_xmat, mjx_model.geom_size,
                  _effective_rgba(scene, mjx_model), cam_pos, cam_mat, fovy_deg, height, width)


def tile_load(scene: Scene, geom_xpos, geom_xmat, geom_size, geom_rgba, cam_pos, cam_mat,
              fovy_deg, height: int, width: int) -> dict[str, jnp.ndarray]:
    """Per type, the number of geoms overlapping each tile (nty, ntx) for one camera.

    Where a count exceeds the scene's budget for that type, the render drops the farthest
    candidates in that tile; use this to size budgets for a scene.
    """
    f32 = jnp.float32
    geom_xmat = jnp.asarray(geom_xmat, f32).reshape(-1, 3, 3)
    u_tiles, v_tiles = _pixel_coords(int(height), int(width), scene.tile, jnp.asarray(fovy_deg, f32))
    arrays = (jnp.asarray(geom_xpos, f32), geom_xmat, jnp.asarray(geom_size, f32),
              jnp.asarray(geom_rgba, f32), jnp.asarray(cam_pos, f32),
              jnp.asarray(cam_mat, f32).reshape(3, 3))
    return {kind: _type_candidates(kind, ids, *arrays, u_tiles, v_tiles)[1].sum(-1)
            for kind, ids in zip(TYPES, scene.ids) if ids}


# --------------------------------------------------------------------------------------------
# Host-side helpers


def tile_images(images, gap: int = 2, gap_value: int = 255) -> np.ndarray:
    """(n, H, W, 3) -> one (H, n*W + (n-1)*gap, 3) strip, left to right."""
    images = np.asarray(images)
    if images.ndim == 3:
        return images
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"tile_images: expected (n, H, W, 3) images, got shape {images.shape}")
    n, h, _, _ = images.shape
    parts = []
    for i in range(n):
        if i and gap:
            parts.append(np.full((h, gap, 3), gap_value, images.dtype))
        parts.append(images[i])
    return np.concatenate(parts, axis=1)


def save_png(path, images) -> None:
    """Write (H, W, 3) or (n, H, W, 3) uint8 images (tiled into a strip) as a PNG, atomically."""
    strip = tile_images(images)
    if strip.dtype != np.uint8:
        raise ValueError(f"save_png: expected uint8 images for {path}, got {strip.dtype}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with atomic_target(path) as tmp:
        try:
            from PIL import Image

            Image.fromarray(strip).save(tmp, format="PNG")
        except ImportError:
            import matplotlib.image

            matplotlib.image.imsave(tmp, strip, format="png")
