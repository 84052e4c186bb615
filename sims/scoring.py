"""The paper's 0-4 rubric, computed from the simulator state.

Stages (cumulative: the score is how far the episode got, each stage only counts once the
previous one has been reached):

1. **grasped** - both finger pads are on the bottle, on opposite sides of its axis, and the
   bottle is lifted off the board (lowest point >= `LIFT_CLEARANCE` above the board top).
2. **upright** - while grasped, the bottle's axis (neck up) is within `UPRIGHT_DEG` of vertical.
3. **bottom on the shelf** - upright, and the bottom face is on the board of its level (within
   `ON_SHELF_TOL` of the board top, over the board).
4. **released and stable** - the gripper is open (pad gap wider than the bottle by
   `RELEASE_MARGIN`), and the bottle has stayed upright, on the shelf and at rest for
   `SETTLE_S` seconds in a row.

Timeout: the paper allows 5 min per episode; its teleoperated episodes average ~100 s
(2500 episodes, ~70 h), so the timeout is ~3x the typical task duration. The scripted sim task
takes ~10 s (`NOMINAL_TASK_S`), so the sim timeout is NOMINAL_TASK_S x 300/100.8 = 30 s
(1500 control steps at 50 Hz). Scores stop changing after the timeout.

A world whose physics went non-finite scores 0 (`episode_score`), whatever stage it reached.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import layouts, mjcf, world
from sims.facts import TaskFacts

PAPER_TIMEOUT_S = 300.0
PAPER_MEAN_EPISODE_S = 70.0 * 3600.0 / 2500.0  # 100.8 s
NOMINAL_TASK_S = 10.0
TIMEOUT_S = float(np.round(NOMINAL_TASK_S * PAPER_TIMEOUT_S / PAPER_MEAN_EPISODE_S))  # 30 s

UPRIGHT_DEG = 15.0
LIFT_CLEARANCE = 0.01  # m
PAD_CONTACT_TOL = 0.004  # m: pad face within this of the bottle surface counts as touching
ON_SHELF_TOL = 0.006  # m
RELEASE_MARGIN = 0.01  # m
SETTLE_S = 1.0
REST_LIN_SPEED = 0.05  # m/s
REST_ANG_SPEED = 0.5  # rad/s


class ScoreState(NamedTuple):
    stage: jax.Array  # int32 in [0, 4]
    settle_count: jax.Array  # int32: consecutive control steps released + upright + on shelf + at rest


def init() -> ScoreState:
    return ScoreState(jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


class StageFlags(NamedTuple):
    grasped: jax.Array
    upright: jax.Array
    on_shelf: jax.Array
    released: jax.Array
    at_rest: jax.Array


def bottle_frame(facts: TaskFacts, data):
    """Centre, axis (unit, towards the neck) of the fallen bottle."""
    b = facts.bottle_body_id
    return data.xpos[b], data.xmat[b][:, 2]


def is_upright(axis: jax.Array) -> jax.Array:
    """The bottle's axis (neck up, last dim xyz) within UPRIGHT_DEG of vertical."""
    return axis[..., 2] > np.cos(np.radians(UPRIGHT_DEG))


def pads_closed(gap: jax.Array, radius: jax.Array) -> jax.Array:
    """The pads (`gap` apart) are no wider than the bottle, within the contact tolerance."""
    return gap < 2 * radius + 2 * PAD_CONTACT_TOL


def stage_flags(facts: TaskFacts, data, layout) -> StageFlags:
    """The instantaneous conditions behind the rubric, from a (single-world) MJX state."""
    half_h = layouts.bottle_half_height(layout.bottle_type)
    radius = layouts.bottle_radius(layout.bottle_type)
    centre, axis = bottle_frame(facts, data)
    top = layouts.board_top(layout.environment, layout.level)

    # Pads: each pad's inner face must touch the bottle's side, on opposite sides of the axis.
    pad_t = mjcf.PAD_HALF[1]
    gap = 2.0 * data.qpos[facts.gripper_qpos]
    touching = []
    sides = []
    for g in facts.pad_geom_ids:
        rel = data.geom_xpos[g] - centre
        along = rel @ axis
        radial = rel - along * axis
        dist = jnp.linalg.norm(radial)
        touching.append((jnp.abs(dist - (radius + pad_t)) < PAD_CONTACT_TOL)
                        & (jnp.abs(along) < half_h))
        sides.append(radial)
    opposite = (sides[0] @ sides[1]) < 0
    closed_on = touching[0] & touching[1] & opposite & pads_closed(gap, radius)

    # Lowest point of the bottle (a cylinder): the bottom rim point lowest in z.
    horiz = jnp.sqrt(jnp.maximum(1.0 - axis[2] ** 2, 0.0))
    lowest = jnp.minimum(centre[2] - half_h * axis[2], centre[2] + half_h * axis[2]) - radius * horiz
    lifted = lowest > top + LIFT_CLEARANCE

    upright = is_upright(axis)
    bottom = centre - half_h * axis
    x_c = layouts.cabinet_x(layout.environment, layout.cabinet)
    y0 = layouts.rail_distance(layout.environment)
    over_board = ((jnp.abs(bottom[0] - x_c) < world.CABINET_WIDTH / 2 - world.WALL_THICKNESS)
                  & (bottom[1] > y0) & (bottom[1] < y0 + world.SHELF_DEPTH))
    # Upright on a flat board the lowest rim point touches first; allow a small tilt.
    on_shelf = upright & over_board & (jnp.abs(lowest - top) < ON_SHELF_TOL)

    released = gap > 2 * radius + RELEASE_MARGIN
    dof = facts.bottle_dof_id
    v = data.qvel[dof:dof + 3]
    w = data.qvel[dof + 3:dof + 6]
    at_rest = (jnp.linalg.norm(v) < REST_LIN_SPEED) & (jnp.linalg.norm(w) < REST_ANG_SPEED)
    return StageFlags(closed_on & lifted, upright, on_shelf, released, at_rest)


def update(score: ScoreState, flags: StageFlags, live: jax.Array, settle_steps: int) -> ScoreState:
    """Advance the cumulative stage by this step's flags (no change unless `live`)."""
    s = score.stage
    s1 = (s >= 1) | flags.grasped
    s2 = s1 & ((s >= 2) | (flags.upright & flags.grasped))
    s3 = s2 & ((s >= 3) | (flags.upright & flags.on_shelf))
    settled = s3 & flags.released & flags.upright & flags.on_shelf & flags.at_rest
    count = jnp.where(settled, score.settle_count + 1, 0)
    s4 = s3 & ((s >= 4) | (count >= settle_steps))
    stage = s1.astype(jnp.int32) + s2 + s3 + s4
    new = ScoreState(stage.astype(jnp.int32), count.astype(jnp.int32))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), new, score)


def episode_score(state) -> jax.Array:
    """0-4 per episode; 0 for worlds whose physics diverged."""
    return jnp.where(state.diverged, 0, state.score.stage)
