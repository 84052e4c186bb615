"""Layouts: what differs between episodes, as a pytree of small arrays.

A `Layout` names the environment (A/B), cabinet, level and bottle type, the fallen bottle's pose
and the carriage's start position on the rails. Everything else about a world (where the boards
and standing bottles are, the bottle's size, mass and colour) follows from these fields inside
`sims.env`, so thousands of different layouts batch as one pytree with a leading axis.

Sampling follows the paper's data: start positions cluster per cabinet and level (Fig. 4): the
carriage starts in front of the fallen bottle, within a few cm along X, at the level's working
height within ~1.5 cm. In-distribution = ID cabinets x ID levels x ID bottle types; OOD = the
cabinet/level combinations never seen (levels 0 and 5 of any cabinet, any level of the OOD
cabinet), with any bottle type including the unseen one.

Evaluation sets (all seeded, environment B by default as in the paper):

- `eval_layouts(seed, n, split, environment, ood)`: n independent layouts from the training
  distribution of the split (the primary table); `ood` picks one OOD factor at a time ("levels":
  ID cabinets at the OOD levels; "cabinet": the OOD cabinet at the ID levels, i.e. unseen X
  values, as the paper's OOD X values come from a different cabinet; "bottle": ID cabinet/level
  combinations with the unseen bottle type) or all of them ("all").
- `eval_grid(split, environment, seed, ood)`: a paper-style grid: 36 X slots (12 per ID
  cabinet) x levels, as the paper's 36 X x 6 Z; per cell the start offset, depth jitter, yaw,
  neck direction and bottle type are drawn from the training distribution.
- `offset_sweep(n_per_cell, dx_values, dz_values)`: ID scenes with the carriage displaced by
  (dx, dz) from the centre of the training start distribution, the paper's central claim
  (success against start offset).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import world

# Shoulder (arm joint 2) at this height above the board of the working level.
SHOULDER_ABOVE_BOARD = 0.25
SHOULDER_ABOVE_LIFT = 0.333  # Panda link1 offset; the lift's origin is the arm base
CARRIAGE_BASE_Z = 0.04  # carriage body height above the floor
START_X_SPREAD = 0.06  # carriage start X = bottle X + U(-spread, spread)
START_Z_SIGMA = 0.015
YAW_SPREAD = np.pi / 6  # bottle axis within +-30 deg of the X axis, neck either way


class Layout(NamedTuple):
    environment: jax.Array  # int32: index into world.ENVIRONMENTS
    cabinet: jax.Array  # int32
    level: jax.Array  # int32
    bottle_type: jax.Array  # int32: index into world.BOTTLE_TYPES
    bottle_pos: jax.Array  # (3,) f32: the fallen bottle's centre, world frame
    bottle_yaw: jax.Array  # f32: heading of the bottle's neck in the XY plane (0 = +X)
    rail_start: jax.Array  # (2,) f32: rail_x, rail_z at reset


def _table(values) -> jax.Array:
    return jnp.asarray(np.asarray(values, dtype=np.float32))


# float32 device copies of world's per-environment tables (and the bottle sizes), so the world
# formulas trace; the formulas themselves are world's.
_CAB_SHIFT = _table(world.CABINET_X_SHIFT)
_LEVEL_SHIFT = _table(world.LEVEL_Z_SHIFT)
_RAIL_DIST = _table(world.RAIL_DISTANCE)
_RADIUS = _table([b.radius for b in world.BOTTLE_TYPES])
_HALF_HEIGHT = _table([b.height / 2 for b in world.BOTTLE_TYPES])


def cabinet_x(environment, cabinet) -> jax.Array:
    return world.cabinet_x(environment, cabinet, _CAB_SHIFT)


def board_top(environment, level) -> jax.Array:
    return world.board_top(environment, level, _LEVEL_SHIFT)


def rail_distance(environment) -> jax.Array:
    return world.rail_distance(environment, _RAIL_DIST)


def bottle_radius(bottle_type) -> jax.Array:
    return _RADIUS[bottle_type]


def bottle_half_height(bottle_type) -> jax.Array:
    """Half the bottle's height (m), its centre to its bottom face."""
    return _HALF_HEIGHT[bottle_type]


def working_rail_z(environment, level) -> jax.Array:
    """The rail_z that puts the shoulder SHOULDER_ABOVE_BOARD above the level's board."""
    return board_top(environment, level) + SHOULDER_ABOVE_BOARD - SHOULDER_ABOVE_LIFT - CARRIAGE_BASE_Z


def _combos(split: str) -> np.ndarray:
    if split == "id":
        return np.array([(c, k) for c in world.ID_CABINETS for k in world.ID_LEVELS], np.int32)
    if split == "ood":
        return np.array([(c, k) for c in range(world.N_CABINETS) for k in range(world.N_LEVELS)
                         if c == world.OOD_CABINET or k in world.OOD_LEVELS], np.int32)
    raise ValueError(f"split must be 'id' or 'ood', got {split!r}")


def _environment_index(environment) -> int | None:
    if environment is None:
        return None
    if isinstance(environment, str):
        if environment not in world.ENV_INDEX:
            raise ValueError(f"environment must be one of {sorted(world.ENV_INDEX)}, got {environment!r}")
        return world.ENV_INDEX[environment]
    if environment not in range(len(world.ENVIRONMENTS)):
        raise ValueError(f"environment index must be in [0, {len(world.ENVIRONMENTS)}), got {environment!r}")
    return int(environment)


def make_layout(environment, cabinet, level, bottle_type, slot_x, yaw, depth_jitter=0.0,
                start_dx=0.0, start_dz=0.0) -> Layout:
    """A layout from its discrete choices and continuous offsets (jnp-traceable)."""
    environment = jnp.asarray(environment, jnp.int32)
    cabinet = jnp.asarray(cabinet, jnp.int32)
    level = jnp.asarray(level, jnp.int32)
    bottle_type = jnp.asarray(bottle_type, jnp.int32)
    x = cabinet_x(environment, cabinet) + slot_x
    y = rail_distance(environment) + world.FALLEN_DEPTH + depth_jitter
    z = board_top(environment, level) + bottle_radius(bottle_type) + 0.0005
    rail = jnp.stack([x + start_dx, working_rail_z(environment, level) + start_dz])
    return Layout(environment, cabinet, level, bottle_type,
                  jnp.stack([x, y, z]).astype(jnp.float32), jnp.asarray(yaw, jnp.float32),
                  rail.astype(jnp.float32))


def _training_pose(k_flip, k_yaw, k_dx, k_dz, k_depth):
    """The continuous draws of the training distribution: bottle yaw (neck either way), the
    carriage start offset from the bottle (dx along X, dz from the working height) and the
    bottle's depth jitter."""
    flip = jax.random.bernoulli(k_flip)
    yaw = jax.random.uniform(k_yaw, (), minval=-YAW_SPREAD, maxval=YAW_SPREAD) + jnp.pi * flip
    dx = jax.random.uniform(k_dx, (), minval=-START_X_SPREAD, maxval=START_X_SPREAD)
    dz = START_Z_SIGMA * jax.random.normal(k_dz, ())
    dz = jnp.clip(dz, -2 * START_Z_SIGMA, 2 * START_Z_SIGMA)
    depth = 0.01 * jax.random.uniform(k_depth, (), minval=-1.0, maxval=1.0)
    return yaw, dx, dz, depth


def _sample_in(rng: jax.Array, combos: np.ndarray, types: tuple[int, ...], env_idx: int | None) -> Layout:
    """One layout: a (cabinet, level) row of `combos`, a bottle type of `types`, the pose from
    the training distribution. The key usage is `sample`'s (collected datasets depend on it)."""
    combos = jnp.asarray(combos)
    k = jax.random.split(rng, 8)
    env = (jnp.int32(env_idx) if env_idx is not None
           else jax.random.randint(k[0], (), 0, len(world.ENVIRONMENTS)))
    combo = combos[jax.random.randint(k[1], (), 0, combos.shape[0])]
    bottle_type = jnp.asarray(types, jnp.int32)[jax.random.randint(k[2], (), 0, len(types))]
    slot_x = jax.random.uniform(k[3], (), minval=-world.SLOT_HALF_SPAN, maxval=world.SLOT_HALF_SPAN)
    yaw, dx, dz, depth = _training_pose(k[4], k[5], k[6], k[7], jax.random.fold_in(rng, 99))
    return make_layout(env, combo[0], combo[1], bottle_type, slot_x, yaw, depth, -dx, dz)


def _split_types(split: str) -> tuple[int, ...]:
    return world.ID_BOTTLE_TYPES if split == "id" else tuple(range(len(world.BOTTLE_TYPES)))


def sample(rng: jax.Array, split: str = "id", environment="A") -> Layout:
    """One random layout; vmap over `rng` for a batch. `environment`: "A", "B", 0, 1 or None
    (uniform over both)."""
    return _sample_in(rng, _combos(split), _split_types(split), _environment_index(environment))


OOD_FACTORS = ("all", "levels", "cabinet", "bottle")


def ood_factor(ood: str) -> tuple[np.ndarray, tuple[int, ...]]:
    """(cabinet/level combinations, bottle types) of one OOD factor (see OOD_FACTORS)."""
    id_combos = _combos("id")
    if ood == "all":  # any unseen cabinet/level combination, any bottle type
        return _combos("ood"), tuple(range(len(world.BOTTLE_TYPES)))
    if ood == "levels":  # unseen Z: the ID cabinets at the OOD levels, seen bottles
        return (np.array([(c, k) for c in world.ID_CABINETS for k in world.OOD_LEVELS], np.int32),
                world.ID_BOTTLE_TYPES)
    if ood == "cabinet":  # unseen X: the OOD cabinet at the ID levels, seen bottles
        return (np.array([(world.OOD_CABINET, k) for k in world.ID_LEVELS], np.int32),
                world.ID_BOTTLE_TYPES)
    if ood == "bottle":  # the unseen bottle type in seen cabinet/level combinations
        return id_combos, world.OOD_BOTTLE_TYPES
    raise ValueError(f"ood must be one of {OOD_FACTORS}, got {ood!r}")


def _split_set(split: str, ood: str) -> tuple[np.ndarray, tuple[int, ...]]:
    if split == "id":
        return _combos("id"), world.ID_BOTTLE_TYPES
    if split == "ood":
        return ood_factor(ood)
    raise ValueError(f"split must be 'id' or 'ood', got {split!r}")


def _base_key(rng_or_seed) -> jax.Array:
    """A seed (int) or a PRNG key (raw or typed) -> a key."""
    if isinstance(rng_or_seed, (int, np.integer)):
        return jax.random.PRNGKey(int(rng_or_seed))
    return rng_or_seed


def eval_layouts(rng_or_seed, n: int, split: str = "id", environment="B", ood: str = "all") -> Layout:
    """`n` independent layouts of `split` ("id" or "ood"; for "ood", `ood` selects the factor:
    "all", "levels", "cabinet" or "bottle", see `ood_factor`), drawn from the training
    distribution of start offsets, yaw and depth. Layout i uses `fold_in(key, i)`, so the first
    m layouts of a larger set are the set of m. `environment`: "A", "B" (default, as the paper
    evaluates), an index, or None (uniform)."""
    if int(n) < 1:
        raise ValueError(f"eval_layouts: n must be >= 1, got {n}")
    _split_set(split, ood)  # bad split / ood fail here
    return _eval_sampler(split, ood, _environment_index(environment), int(n))(_base_key(rng_or_seed))


@functools.lru_cache(maxsize=None)
def _eval_sampler(split: str, ood: str, env_idx: int | None, n: int):
    """The jitted draw of `eval_layouts` (one compilation per set and size)."""
    combos, types = _split_set(split, ood)

    def draw(base):
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))
        return jax.vmap(lambda k: _sample_in(k, combos, types, env_idx))(keys)

    return jax.jit(draw)


def eval_grid(split: str = "id", environment="B", seed: int = 0, ood: str = "all") -> Layout:
    """A paper-style evaluation grid as a batched Layout (seeded; environment B as in the paper):
    36 X slots x levels, like the paper's 36 X x 6 Z (it is our grid, not the paper's cells).

    "id": the 4 ID levels x 36 X slots (12 in each of the 3 ID cabinets) = 144 cells.
    "ood" (`ood` picks the factor): "levels": the 2 OOD levels x the same 36 slots (72);
    "cabinet": the OOD cabinet's 12 slots (unseen X) x the 4 ID levels (48); "bottle": the 144
    ID cells with the unseen bottle type; "all": levels + cabinet cells (120) with any bottle type.
    Every cell draws, from `fold_in(PRNGKey(seed), cell)`, its bottle type (uniform over the
    set's types), neck direction, yaw, depth jitter and carriage start offset from the training
    distribution, each independently of the others."""
    env_idx = _environment_index(environment)
    if env_idx is None:
        raise ValueError("eval_grid: environment must be 'A' or 'B' (the paper evaluates in B)")
    ns = world.SLOTS_PER_CABINET
    id_cells = [(c, k, s) for k in world.ID_LEVELS for c in world.ID_CABINETS for s in range(ns)]
    levels = [(c, k, s) for k in world.OOD_LEVELS for c in world.ID_CABINETS for s in range(ns)]
    cabinet = [(world.OOD_CABINET, k, s) for k in world.ID_LEVELS for s in range(ns)]
    if split == "id":
        cells, types = id_cells, world.ID_BOTTLE_TYPES
    elif split == "ood":
        _, types = ood_factor(ood)
        cells = {"all": levels + cabinet, "levels": levels, "cabinet": cabinet, "bottle": id_cells}[ood]
    else:
        raise ValueError(f"split must be 'id' or 'ood', got {split!r}")
    return _grid_sampler(env_idx, tuple(types))(jax.random.PRNGKey(int(seed)),
                                                 jnp.asarray(np.asarray(cells, np.int32)))


@functools.lru_cache(maxsize=None)
def _grid_sampler(env_idx: int, types: tuple[int, ...]):
    """The jitted per-cell draws of `eval_grid`: (key, (n, 3) cabinet/level/slot cells) -> Layout."""
    slots = jnp.asarray(world.slot_offsets(), jnp.float32)

    def cell(base, i, c):
        k = jax.random.split(jax.random.fold_in(base, i), 6)
        bottle_type = jnp.asarray(types, jnp.int32)[jax.random.randint(k[0], (), 0, len(types))]
        yaw, dx, dz, depth = _training_pose(*k[1:6])
        return make_layout(env_idx, c[0], c[1], bottle_type, slots[c[2]], yaw, depth, -dx, dz)

    return jax.jit(lambda base, cells: jax.vmap(cell, in_axes=(None, 0, 0))(
        base, jnp.arange(cells.shape[0]), cells))


# The sweep's default offsets: |dx| to 20 cm along X and |dz| to 8 cm along Z, against training
# starts within +-6 cm (X) and +-3 cm (Z) of the centre.
SWEEP_DX = tuple(np.round(np.linspace(-0.20, 0.20, 9), 4).tolist())
SWEEP_DZ = tuple(np.round(np.linspace(-0.08, 0.08, 5), 4).tolist())


def offset_sweep(n_per_cell: int, dx_values=SWEEP_DX, dz_values=SWEEP_DZ, environment="B",
                 seed: int = 0) -> tuple[Layout, jax.Array]:
    """Success against the start offset (the paper's central claim): `n_per_cell` ID scenes (ID
    cabinets, levels and bottle types, poses from the training distribution), each repeated at
    every (dx, dz) of the grid `dx_values` x `dz_values`, with the carriage started at
    rail_x = bottle X + dx and rail_z = the level's working height + dz (the centre of the
    training start distribution displaced by (dx, dz)). The same scenes appear in every cell, so
    cells differ only by the offset (paired).

    Returns (Layout of len(dx) * len(dz) * n_per_cell worlds, ordered dx-major then dz then
    scene, and the (N, 2) float32 (dx, dz) of each world)."""
    dx = np.asarray(dx_values, np.float32).ravel()
    dz = np.asarray(dz_values, np.float32).ravel()
    if int(n_per_cell) < 1 or dx.size == 0 or dz.size == 0:
        raise ValueError(f"offset_sweep: need n_per_cell >= 1 and non-empty dx/dz values, got "
                         f"{n_per_cell}, {dx.size} dx, {dz.size} dz")
    scenes = eval_layouts(seed, int(n_per_cell), "id", environment)
    cells = np.stack(np.meshgrid(dx, dz, indexing="ij"), -1).reshape(-1, 2)
    offsets = np.repeat(cells, int(n_per_cell), axis=0)
    reps = len(cells)
    lay = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * reps), scenes)
    off = jnp.asarray(offsets)
    centre = jnp.stack([lay.bottle_pos[:, 0], jax.vmap(working_rail_z)(lay.environment, lay.level)], -1)
    return lay._replace(rail_start=(centre + off).astype(jnp.float32)), off
