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
"""

from __future__ import annotations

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


_CAB_SHIFT = _table([e.cabinet_x_shift for e in world.ENVIRONMENTS])
_LEVEL_SHIFT = _table([e.level_z_shift for e in world.ENVIRONMENTS])
_RAIL_DIST = _table([e.rail_distance for e in world.ENVIRONMENTS])
_RADIUS = _table([b.radius for b in world.BOTTLE_TYPES])


def cabinet_x(environment, cabinet) -> jax.Array:
    return world.CABINET_X0 + cabinet * world.CABINET_WIDTH + _CAB_SHIFT[environment]


def board_top(environment, level) -> jax.Array:
    return world.FIRST_BOARD_TOP + level * world.LEVEL_PITCH + _LEVEL_SHIFT[environment]


def rail_distance(environment) -> jax.Array:
    return _RAIL_DIST[environment]


def bottle_radius(bottle_type) -> jax.Array:
    return _RADIUS[bottle_type]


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


def sample(rng: jax.Array, split: str = "id", environment="A") -> Layout:
    """One random layout; vmap over `rng` for a batch. `environment`: "A", "B", 0, 1 or None
    (uniform over both)."""
    combos = jnp.asarray(_combos(split))
    types = world.ID_BOTTLE_TYPES if split == "id" else tuple(range(len(world.BOTTLE_TYPES)))
    env_idx = _environment_index(environment)
    k = jax.random.split(rng, 8)
    env = (jnp.int32(env_idx) if env_idx is not None
           else jax.random.randint(k[0], (), 0, len(world.ENVIRONMENTS)))
    combo = combos[jax.random.randint(k[1], (), 0, combos.shape[0])]
    bottle_type = jnp.asarray(types, jnp.int32)[jax.random.randint(k[2], (), 0, len(types))]
    slot_x = jax.random.uniform(k[3], (), minval=-world.SLOT_HALF_SPAN, maxval=world.SLOT_HALF_SPAN)
    flip = jax.random.bernoulli(k[4])
    yaw = jax.random.uniform(k[5], (), minval=-YAW_SPREAD, maxval=YAW_SPREAD) + jnp.pi * flip
    dx = jax.random.uniform(k[6], (), minval=-START_X_SPREAD, maxval=START_X_SPREAD)
    dz = START_Z_SIGMA * jax.random.normal(k[7], ())
    dz = jnp.clip(dz, -2 * START_Z_SIGMA, 2 * START_Z_SIGMA)
    depth = 0.01 * jax.random.uniform(jax.random.fold_in(rng, 99), (), minval=-1.0, maxval=1.0)
    return make_layout(env, combo[0], combo[1], bottle_type, slot_x, yaw, depth, -dx, dz)


def eval_grid(split: str = "id", environment="B") -> Layout:
    """The paper's evaluation grid as a batched Layout (deterministic; environment B as in the
    paper). "id": the 4 ID levels x 36 X values (12 bottle slots in each of the 3 ID cabinets).
    "ood": the 2 OOD levels x the same 36 X values, plus the OOD cabinet's 12 slots at the 4 ID
    levels (unseen X). Bottle types cycle over the split's types (the unseen type only in "ood").
    The carriage starts square in front of the bottle at the level's working height."""
    env_idx = _environment_index(environment)
    if env_idx is None:
        raise ValueError("eval_grid: environment must be 'A' or 'B' (the paper evaluates in B)")
    slots = world.slot_offsets()
    if split == "id":
        cells = [(c, k, s) for k in world.ID_LEVELS for c in world.ID_CABINETS for s in range(len(slots))]
        types = world.ID_BOTTLE_TYPES
    elif split == "ood":
        cells = [(c, k, s) for k in world.OOD_LEVELS for c in world.ID_CABINETS for s in range(len(slots))]
        cells += [(world.OOD_CABINET, k, s) for k in world.ID_LEVELS for s in range(len(slots))]
        types = tuple(range(len(world.BOTTLE_TYPES)))
    else:
        raise ValueError(f"split must be 'id' or 'ood', got {split!r}")
    cells = np.asarray(cells, np.int32)
    n = len(cells)
    idx = np.arange(n)
    bottle_type = np.asarray(types, np.int32)[idx % len(types)]
    # Alternate the neck direction and tilt the axis a little so both mirror cases are covered.
    yaw = np.where(idx % 2 == 0, 0.0, np.pi) + np.where((idx // 2) % 2 == 0, 0.15, -0.15)
    return jax.vmap(make_layout)(
        jnp.full(n, env_idx, jnp.int32), jnp.asarray(cells[:, 0]), jnp.asarray(cells[:, 1]),
        jnp.asarray(bottle_type), jnp.asarray(slots[cells[:, 2]], jnp.float32),
        jnp.asarray(yaw, jnp.float32),
    )
