"""The scripted expert: the teleoperator's stand-in for the bottle-recovery task (jit/vmap-able).

```python
from sims import expert as ex
bot = ex.Expert(env.facts, env.world_model)    # env: sims.env.BottleRecoveryEnv
es = bot.init(env_state, rng)                  # draws this episode's operator "style"
action, es = bot.step(es, env_state, rng)      # (10,) absolute joint targets, GHOST order
```

It sees privileged simulator state (bottle pose, board heights): it plays the teleoperator, the
policy never sees any of this. Strategy, per phase of a small state machine (`PHASES`):

  wait -> approach -> descend -> close -> lift -> upright -> place -> release -> backoff -> home
  -> done

The fallen bottle is grasped across its axis, from above (tilted 9-13 deg towards the robot),
as low as the open fingertips allow (`tip_clearance`), with the hand's x axis along the bottle
pointing towards -X. Lifted just clear of the board, it is brought upright by rotating it *in
the grasp*: the wrist turns the hand until its approach axis is horizontal and the bottle axis
vertical, neck up (the neck ends up pointing where the hand's x axis points, so the approach
finishes pointing along the neck's original heading, tilted `approach_yaw` into the shelf). It
is then lowered until its bottom touches the board (closed loop on the live bottle pose),
released, and the hand backs off along its approach axis before returning home. The Z rail
lowers the shoulder a few cm while the hand works in the shelf and comes back up at the end;
the X rail mostly stays put (as in the paper's data) but sometimes re-centres the carriage on
the bottle during the approach.

The arm's links are visual only in the physics, so the plan alone keeps them out of the shelf
(`sims.contacts` measures it). The gap between two boards (31 cm) is shorter than the open hand
and wrist standing over the bottle (27 cm above the fingertips, which must pass over the
bottle's 6.5 cm): the hand comes in tilted ~30 deg towards the robot (`ENTRY_TILT_DEG`, its
wrist then out of the shelf), to a pre-grasp on that approach's line through the bottle's axis,
rolls about the axis to the grasp tilt while closing in, and after closing rolls back before
the turn. While it waits at the start the arm swings its elbow aside and low (the IK's
null-space task, `ELBOW_ASIDE`): with the Panda's usual elbow-up posture the forearm reaches
down into the shelf through the board above whenever the wrist is inside. During the turn the
grasp point's height is kept, from the bottle's live pose in the hand, between the bottle's
bottom clearing its board and the wrist clearing the board above (`_turn_height`). The way home
first leaves the shelf, then rises and turns the hand upright.

Holding the bottle while it is turned is the hard part: the pads close on the bottle's side
off its axis (the fingertips must clear the board: 3-8 mm off for the small bottle), and while
the hand turns, the bottle creeps along the pads towards the fingertips. Once its axis is ~17 mm
off the pad centres the rubric no longer counts it as grasped, so it is never "upright while
grasped" (the cause of every failure of the earlier expert, 9-14% of layouts). The creep is the soft
friction constraint's drift, not Coulomb sliding (measured |f_t| < 0.5 mu f_n while it creeps):
stiff pad contacts (`sims.mjcf`: solimp 0.99, solreffriction 0.008), a firmer squeeze (gripper
gain 2400), a grasp nearer the axis (tilt-aware `tip_clearance`, at most 12 deg of tilt) and a
slower turn (2.0 s nominal) cut the creep from 4-14 mm (median 6) to 1-4 mm (median 1.4) on
24 + 24 random layouts; a retry (regrasp from the approach) remains for a bottle that drops.

Commands come from Cartesian grasp-point targets: each phase interpolates from where the
previous phase left the command to its target with a minimum-jerk profile (position) and a
quaternion slerp (orientation), and damped least squares on MJX Jacobians
(`sims.kinematics.solve_ik`, warm-started from the previous step's solution, with the rails at
their commanded values) turns the commanded pose into arm joint targets every control step.

Human-like variation, all seeded: per-episode speed, grasp point along the bottle, grasp and
entry tilts, approach path (a curved path through a random via point), an aiming error on the
approach that is corrected during the descent, pre-grasp distance, lift height and clearance,
placement spot, final approach heading, rail usage, a small hand tremor, and random pauses
between phases (drawn from the per-step rng at each phase change). No Python control flow on
traced values: the phase machine is `jnp.where` over per-phase tables.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import kinematics, layouts, mjcf, scoring, world
from sims.facts import TaskFacts

PHASES = ("wait", "approach", "descend", "close", "lift", "upright", "place", "release",
          "backoff", "home", "done")
P = {name: i for i, name in enumerate(PHASES)}
N_PHASES = len(PHASES)

# Nominal phase durations (s) at speed 1; "done" is the final hold before the episode ends.
# While it waits the arm swings its elbow aside (ELBOW_ASIDE) with the hand held still.
NOMINAL_S = np.array([0.9, 1.6, 0.9, 0.5, 0.7, 2.0, 0.7, 0.45, 0.7, 1.3, 0.4], np.float32)
SPEED_RANGE = (0.8, 1.3)  # duration divisor per episode
DURATION_JITTER = 0.15  # each phase's duration x U(1 - j, 1 + j)
PAUSE_PROB = 0.3  # chance of a pause after a phase
PAUSE_S = (0.1, 0.5)
MAX_PAUSES_S = 1.6  # total pause budget per episode (bounds the episode length)
IK_ITERS = 3
MAX_RETRIES = 2
# Grasp point along the bottle, from its centre of mass (m): the soft pad contacts give little
# torsional grip, so any lever arm of the weight turns the bottle in the hand while it is
# brought upright; within a few mm of the centre of mass it follows the hand.
GRASP_ALONG = (-0.004, 0.004)
# Closed-gripper target this far inside the bottle's surface (m), per episode: with the
# gripper's gain (`mjcf.GRIPPER_KP`) the fingers then squeeze with ~40-60 N.
GRIP_SQUEEZE = (0.024, 0.032)
# Approach tilt from vertical towards the robot (deg). A tilted grasp sits further from the
# bottle's axis (the grasp point stays above `tip_clearance`) and the turn to upright then
# starts from further away: measured on the small bottle, it creeps 2-4x further along the
# pads at 15-20 deg than near 0 deg. Below ~9 deg the wrist sits so deep in the shelf that a
# forearm coming down from a raised elbow (as near the side walls, see ELBOW_REACH) cuts the
# board above the bottle's level (sims.contacts: 1-3 cm at 0 deg).
GRASP_TILT_DEG = (9.0, 13.0)
# The shelf's gap (31 cm between boards) is shorter than the open hand standing upright over the
# bottle (fingertips above the bottle's top, 6.5 cm, plus 27 cm of hand and wrist): the hand
# comes in and leaves tilted this far towards the robot (deg), its wrist then out of the shelf,
# rolls about the bottle's axis to the grasp tilt to close and back to this tilt to start the turn.
ENTRY_TILT_DEG = (28.0, 34.0)
# Pre-grasp: the grasp point this far from the bottle's axis along the entry approach (m): the
# far finger then passes over the bottle while the hand stays under the board above.
PRE_DISTANCE = (0.05, 0.06)
# Link7's origin sits this far behind the grasp point along the approach axis (hand offset +
# TCP_Z), its link6 capsule WRIST_RADIUS around it: the top of the arm when the hand is upright.
WRIST_BEHIND_TCP = 0.107 + mjcf.TCP_Z
WRIST_RADIUS = 0.045
# Fraction of each phase by which some components of the motion are done: the approach descends
# and tilts before it goes into the shelf, the way home leaves the shelf before it rises and
# turns the hand upright (the upper board is in the way of either), and the turn raises the
# bottle early (its bottom end swings down while the wrist swings back).
APPROACH_LEAD = 0.7
HOME_LEAD, HOME_LAG = 0.6, 0.35
# Elbow posture (the IK's null-space task): this far to the wrist's side of the grasp point
# (the side the wrist swings to when the bottle is turned) and this high above the bottle's
# board. With the elbow up (the Panda's usual posture, ~50 cm above the board) the forearm
# descends into the shelf through the board above whenever the wrist is inside the shelf.
ELBOW_ASIDE, ELBOW_HEIGHT = 0.30, 0.25
# ... but at most this far (m) along X from the cabinet's centre (in front of the shelf, the
# wall's inner face is at 0.44): further out the forearm, from the elbow to the wrist inside
# the shelf, and the wrist's link6 capsule, which points back along it, reach the wall's front
# edge. Where that leaves the elbow less room aside it is raised instead (`step`).
ELBOW_REACH = 0.42
NULL_STEP = 0.015  # rad per IK iteration of that swivel (3 iterations per control step)
# While the bottle is turned, its lowest point stays TURN_CLEARANCE above its board (from its
# live pose in the hand) and the top of the wrist ARM_CLEARANCE under the board above.
TURN_CLEARANCE, ARM_CLEARANCE = 0.01, 0.006

GRIPPER_OPEN = mjcf.GRIPPER_OPEN
# Grasp point at least this far above the board: the open fingertips reach FINGERTIP_REACH past
# it along the approach axis and FINGERTIP_SIDE to either side, so the lower one clears the board
# by TIP_MARGIN at small tilts; above TIP_CLEARANCE_MAX the fingertip may touch the board (and
# slides on it while the fingers close). Lower is better: the pads then close nearer the
# bottle's axis, leaving more pad for the bottle to creep along while it is turned.
FINGERTIP_REACH = mjcf.PAD_HALF[2] + 0.002 + 0.006  # pad half-length + tip sphere offset + radius
FINGERTIP_SIDE = GRIPPER_OPEN + mjcf.PAD_HALF[1]  # open finger travel + the tip's offset on the pad
TIP_MARGIN = 0.002
TIP_CLEARANCE_MAX = 0.036
PLACE_PRESS = 0.002  # command the bottom this far into the board so it really touches


def _grasp_span_table():
    """Per bottle type: centre and usable half-span (m, along the axis from the body centre)
    of the straight part of the collision capsule where both pads sit fully on the side (on
    the rounded end the squeeze would push the bottle out along its axis)."""
    centre, half = [], []
    for bt in world.BOTTLE_TYPES:
        radius, half_len, z = mjcf.bottle_geometry(bt)["capsule"]
        centre.append(z)
        half.append(half_len - mjcf.PAD_HALF[0] - 0.006)
    return jnp.asarray(np.array(centre, np.float32)), jnp.asarray(np.array(half, np.float32))


def tip_clearance(tilt: jax.Array) -> jax.Array:
    """Lowest grasp-point height above the board for an approach tilted `tilt` (rad)."""
    reach = FINGERTIP_REACH * jnp.cos(tilt) + FINGERTIP_SIDE * jnp.sin(tilt) + TIP_MARGIN
    return jnp.minimum(reach, TIP_CLEARANCE_MAX)


def max_episode_steps(control_dt: float) -> int:
    """An upper bound on the expert's episode length in control steps (slowest style)."""
    slowest = NOMINAL_S * (1 + DURATION_JITTER) / SPEED_RANGE[0]
    return int(np.ceil((slowest.sum() + MAX_PAUSES_S) / control_dt)) + N_PHASES


class Style(NamedTuple):
    """One episode's operator style (drawn once by `Expert.init`)."""

    speed: jax.Array  # durations are divided by this
    grasp_along: jax.Array  # grasp point along the bottle from its centre of mass (m)
    grasp_tilt: jax.Array  # approach tilted this far (rad) from vertical towards the robot
    entry_tilt: jax.Array  # approach tilted this far (rad) while coming in and starting the turn
    pre_distance: jax.Array  # pre-grasp: the grasp point this far from the bottle's axis (m)
    via: jax.Array  # (3,) bend of the approach path at its middle (m)
    aim_error: jax.Array  # (3,) pre-grasp aiming error, corrected while descending (m)
    lift_height: jax.Array  # grasp point raised this far (m) before the turn
    lift_clearance: jax.Array  # bottle bottom above the board once upright (m)
    place_offset: jax.Array  # (2,) placement spot relative to the pick-up spot (m)
    approach_yaw: jax.Array  # final horizontal approach heading into the shelf (rad)
    rail_x_gain: jax.Array  # fraction of the carriage-to-bottle X offset the rail removes
    rail_z_drop: jax.Array  # Z rail lowered this far (m) from the approach to the back-off
    backoff: jax.Array  # back-off distance after release (m)
    squeeze: jax.Array  # closed-gripper target inside the bottle's surface (m)
    tremor_amp: jax.Array  # (3,) m
    tremor_freq: jax.Array  # (3,) Hz
    tremor_phase: jax.Array  # (3,) rad


class ExpertState(NamedTuple):
    phase: jax.Array  # int32 index into PHASES
    t_phase: jax.Array  # int32 control steps spent in the phase
    t: jax.Array  # int32 control steps since reset
    duration: jax.Array  # int32 steps of motion in the current phase
    pause: jax.Array  # int32 steps of hold after the motion
    pause_left: jax.Array  # f32 remaining pause budget (steps)
    start_pos: jax.Array  # (3,) commanded grasp-point position when the phase began
    start_quat: jax.Array  # (4,) commanded hand orientation when the phase began
    start_rail: jax.Array  # (2,)
    start_grip: jax.Array  # ()
    cmd_pos: jax.Array  # (3,) current command
    cmd_quat: jax.Array  # (4,)
    cmd_rail: jax.Array  # (2,)
    cmd_grip: jax.Array  # ()
    q_arm: jax.Array  # (7,) last IK solution (warm start)
    home_pos: jax.Array  # (3,)
    home_quat: jax.Array  # (4,)
    rail0: jax.Array  # (2,) rails at reset
    neck_sign: jax.Array  # +1 if the fallen bottle's neck points towards +X, else -1
    grasp_quat: jax.Array  # (4,)
    entry_quat: jax.Array  # (4,) the grasp frame tilted by entry_tilt (approach, turn's start)
    upright_quat: jax.Array  # (4,)
    pick_pos: jax.Array  # (3,) the fallen bottle's centre at reset (or at the last regrasp)
    retries: jax.Array  # int32 regrasps so far
    style: Style


# ---- rotations ---------------------------------------------------------------------------


def frame(x_axis, z_axis) -> jax.Array:
    """Rotation matrix with z along `z_axis` and x along `x_axis` made orthogonal to it."""
    z = z_axis / jnp.linalg.norm(z_axis)
    x = x_axis - (x_axis @ z) * z
    x = x / jnp.linalg.norm(x)
    return jnp.stack([x, jnp.cross(z, x), z], axis=1)


def mat_to_quat(m: jax.Array) -> jax.Array:
    """(w, x, y, z) of a rotation matrix; branch-free (all four Shepperd cases, pick the best)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cands = jnp.stack([
        jnp.stack([1 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
        jnp.stack([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]),
        jnp.stack([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2], m[1, 2] + m[2, 1]]),
        jnp.stack([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m[0, 0] - m[1, 1] + m[2, 2]]),
    ])
    k = jnp.argmax(jnp.stack([tr, m[0, 0], m[1, 1], m[2, 2]]))
    q = cands[k]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_to_mat(q: jax.Array) -> jax.Array:
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


quat_mul = kinematics.quat_mul


def slerp(q0: jax.Array, q1: jax.Array, f: jax.Array) -> jax.Array:
    """Shortest-arc spherical interpolation between unit quaternions."""
    d = q0 @ q1
    q1 = jnp.where(d < 0, -q1, q1)
    d = jnp.abs(d)
    theta = jnp.arccos(jnp.clip(d, -1.0, 1.0))
    sin = jnp.sin(theta)
    small = sin < 1e-4
    safe = jnp.where(small, 1.0, sin)
    a = jnp.where(small, 1 - f, jnp.sin((1 - f) * theta) / safe)
    b = jnp.where(small, f, jnp.sin(f * theta) / safe)
    q = a * q0 + b * q1
    return q / jnp.linalg.norm(q)


def min_jerk(tau: jax.Array) -> jax.Array:
    tau = jnp.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


# ---- the expert ----------------------------------------------------------------------------


def _uniform(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=lo, maxval=hi)


def sample_style(rng: jax.Array) -> Style:
    k = jax.random.split(rng, 19)
    rail_moves = jax.random.bernoulli(k[9], 0.35)
    return Style(
        speed=_uniform(k[0], *SPEED_RANGE),
        grasp_along=_uniform(k[1], *GRASP_ALONG),
        grasp_tilt=_uniform(k[2], *np.radians(GRASP_TILT_DEG)),
        entry_tilt=_uniform(k[17], *np.radians(ENTRY_TILT_DEG)),
        pre_distance=_uniform(k[3], *PRE_DISTANCE),
        # Inside the shelf the hand has ~1 cm to either side of its path (bottle, boards):
        # the bend and the aiming error are small across the shelf and in height.
        via=_uniform(k[4], jnp.array([-0.04, -0.02, -0.01]), jnp.array([0.04, 0.02, 0.01]), (3,)),
        aim_error=_uniform(k[5], jnp.array([-0.015, -0.004, -0.003]), jnp.array([0.015, 0.004, 0.004]), (3,)),
        lift_height=_uniform(k[18], 0.022, 0.028),
        lift_clearance=_uniform(k[6], 0.02, 0.035),
        place_offset=_uniform(k[7], jnp.array([-0.03, 0.0]), jnp.array([0.03, 0.05]), (2,)),
        approach_yaw=_uniform(k[8], np.radians(25.0), np.radians(35.0)),
        rail_x_gain=jnp.where(rail_moves, _uniform(k[10], 0.3, 0.9), 0.0),
        rail_z_drop=_uniform(k[11], 0.03, 0.05),
        backoff=_uniform(k[12], 0.08, 0.09),
        squeeze=_uniform(k[16], *GRIP_SQUEEZE),
        tremor_amp=_uniform(k[13], 0.0, 0.0015, (3,)),
        tremor_freq=_uniform(k[14], 0.3, 1.2, (3,)),
        tremor_phase=_uniform(k[15], 0.0, 2 * np.pi, (3,)),
    )


class Expert:
    """Scripted bottle-recovery expert for one `BottleRecoveryEnv` (see the module doc).

    `facts`: the env's static ids and dimensions (`env.facts`); `world_model`: layout -> that
    world's MJX model (`env.world_model`, for the IK). `init` and `step` are pure functions of
    their arguments, so they jit and vmap over worlds.
    """

    def __init__(self, facts: TaskFacts, world_model: Callable[[Any], Any],
                 ik_iters: int = IK_ITERS):
        self.facts = facts
        self.world_model = world_model
        self.ik_iters = int(ik_iters)
        self.dt = float(facts.control_dt)
        self.nominal_steps = NOMINAL_S / self.dt
        self.max_steps = max_episode_steps(self.dt)

    # -- privileged observations --------------------------------------------------------------
    def _bottle(self, env_state):
        return scoring.bottle_frame(self.facts, env_state.data)

    def _tcp(self, env_state):
        return kinematics.tcp_frame(self.facts, env_state.data)

    def _draw_timing(self, key, phase, speed, pause_left):
        """Duration and trailing pause (steps) of `phase`, drawn when it starts."""
        k1, k2, k3 = jax.random.split(key, 3)
        jitter = _uniform(k1, 1 - DURATION_JITTER, 1 + DURATION_JITTER)
        duration = jnp.maximum(1.0, jnp.round(jnp.asarray(self.nominal_steps)[phase] * jitter / speed))
        wants = jax.random.bernoulli(k2, PAUSE_PROB) & (phase != P["done"]) & (phase != P["wait"])
        pause = jnp.where(wants, jnp.round(_uniform(k3, *PAUSE_S) / self.dt), 0.0)
        pause = jnp.minimum(pause, pause_left)
        return duration.astype(jnp.int32), pause.astype(jnp.int32), pause_left - pause

    def _frames(self, style: Style, axis: jax.Array):
        """Neck side (+1: towards +X), grasp, upright and entry hand orientations for a bottle
        lying along `axis` (unit, towards the neck)."""
        neck = axis.at[2].set(0.0)
        neck = neck / jnp.maximum(jnp.linalg.norm(neck), 1e-6)
        sx = jnp.where(neck[0] >= 0, 1.0, -1.0)
        # Grasp: hand x along the bottle towards -X (the wrist then stays near its home
        # heading), approach from above tilted towards the robot.
        x_g = -sx * neck
        side = jnp.cross(jnp.array([0.0, 0.0, 1.0]), x_g)
        side = side * jnp.where(side[1] >= 0, 1.0, -1.0)  # horizontal, into the shelf

        def tilted(tilt):
            z = -jnp.cos(tilt) * jnp.array([0.0, 0.0, 1.0]) + jnp.sin(tilt) * side
            return mat_to_quat(frame(x_g, z))

        # Upright: the hand's x (and with it the bottle's axis, neck up) vertical, approach
        # horizontal along the neck's old heading, turned into the shelf.
        h = jnp.array([sx * jnp.cos(style.approach_yaw), jnp.sin(style.approach_yaw), 0.0])
        upright = frame(jnp.array([0.0, 0.0, 1.0]) * (-sx), h)
        return sx, tilted(style.grasp_tilt), mat_to_quat(upright), tilted(style.entry_tilt)

    def holds_bottle(self, env_state) -> jax.Array:
        """The bottle's axis passes between the pads (privileged check used for regrasps)."""
        centre, axis = self._bottle(env_state)
        tcp, _ = self._tcp(env_state)
        rel = tcp - centre
        radial = rel - (rel @ axis) * axis
        radius = layouts.bottle_radius(env_state.layout.bottle_type)
        return jnp.linalg.norm(radial) < radius + 0.012

    def init(self, env_state, rng: jax.Array) -> ExpertState:
        facts = self.facts
        k_style, k_time = jax.random.split(rng)
        style = sample_style(k_style)
        centre, axis = self._bottle(env_state)
        sx, grasp_quat, upright_quat, entry_quat = self._frames(style, axis)
        pos, mat = self._tcp(env_state)
        quat = mat_to_quat(mat)
        rail = env_state.data.qpos[facts.rail_qpos]
        duration, pause, left = self._draw_timing(k_time, P["wait"], style.speed, MAX_PAUSES_S / self.dt)
        return ExpertState(
            phase=jnp.int32(P["wait"]), t_phase=jnp.int32(0), t=jnp.int32(0),
            duration=duration, pause=pause, pause_left=jnp.asarray(left, jnp.float32),
            start_pos=pos, start_quat=quat, start_rail=rail, start_grip=jnp.float32(GRIPPER_OPEN),
            cmd_pos=pos, cmd_quat=quat, cmd_rail=rail, cmd_grip=jnp.float32(GRIPPER_OPEN),
            q_arm=env_state.data.qpos[facts.arm_qpos],
            home_pos=pos, home_quat=quat, rail0=rail, neck_sign=sx,
            grasp_quat=grasp_quat, entry_quat=entry_quat, upright_quat=upright_quat,
            pick_pos=centre, retries=jnp.int32(0), style=style,
        )

    def resume(self, env_state, rng: jax.Array, start_state) -> tuple[ExpertState, jax.Array]:
        """The expert taking over at `env_state`, a state some other controller (a policy)
        reached in an episode that began at `start_state` (its home pose and rail origin come
        from there). Its phase comes from the live state, its plan from the live hand pose:

        - bottle not between the pads, lying: "approach", planned afresh on where the bottle now
          lies (what its own regrasp does);
        - between the pads, gripper still open: "close" where the hand is;
        - closed on it, not upright: "lift", then the turn; the grasp is the live one and the
          upright hand pose is the live grasp turned as the expert turns its own grasp (the
          turn's closed loop on the bottle's measured axis then corrects the rest);
        - in the hand and upright: "place" (lower until the bottom touches), release, back off;
        - upright between open pads (just released): "backoff", then home.

        Returns (expert state, able). `able` is False where nothing is left that it would do:
        the bottle stands upright and the hand is away from it."""
        facts = self.facts
        k_init, k_time = jax.random.split(rng)
        es = self.init(start_state, k_init)
        centre, axis = self._bottle(env_state)
        sx, grasp_quat, upright_quat, entry_quat = self._frames(es.style, axis)
        pos, mat = self._tcp(env_state)
        quat = mat_to_quat(mat)
        rail = env_state.data.qpos[facts.rail_qpos]
        grip = env_state.data.qpos[facts.gripper_qpos]
        held = self.holds_bottle(env_state)
        upright = scoring.is_upright(axis)
        closed = scoring.pads_closed(2.0 * grip, layouts.bottle_radius(env_state.layout.bottle_type))
        phase = jnp.where(~held, P["approach"],
                          jnp.where(upright, jnp.where(closed, P["place"], P["backoff"]),
                                    jnp.where(closed, P["lift"], P["close"])))
        # The same world-frame turns the expert applies to its designed grasp (the roll to the
        # entry tilt while the bottle still lies, then the turn), applied to this one.
        inv_grasp = grasp_quat * jnp.array([1.0, -1.0, -1.0, -1.0])
        live_upright = quat_mul(quat_mul(upright_quat, inv_grasp), quat)
        lying = ~scoring.is_upright(axis) & (jnp.abs(axis[2]) < 0.3)
        live_entry = jnp.where(lying, quat_mul(quat_mul(entry_quat, inv_grasp), quat), quat)
        duration, pause, left = self._draw_timing(k_time, phase, es.style.speed,
                                                  MAX_PAUSES_S / self.dt)
        es = es._replace(
            phase=phase.astype(jnp.int32), t_phase=jnp.int32(0), t=env_state.t,
            duration=duration, pause=pause, pause_left=jnp.asarray(left, jnp.float32),
            start_pos=pos, start_quat=quat, start_rail=rail, start_grip=grip,
            cmd_pos=pos, cmd_quat=quat, cmd_rail=rail, cmd_grip=grip,
            q_arm=env_state.data.qpos[facts.arm_qpos], neck_sign=sx,
            grasp_quat=jnp.where(held, quat, grasp_quat),
            entry_quat=jnp.where(held, live_entry, entry_quat),
            upright_quat=jnp.where(held & upright, quat,
                                   jnp.where(held, live_upright, upright_quat)),
            pick_pos=centre)
        return es, held | ~upright

    # -- per-phase targets ----------------------------------------------------------------------
    def _targets(self, es: ExpertState, env_state):
        """Target (pos, quat, rail, grip) of every phase, from the live privileged state."""
        st, lay = es.style, env_state.layout
        centre, axis = self._bottle(env_state)
        top = layouts.board_top(lay.environment, lay.level)
        half_h = layouts.bottle_half_height(lay.bottle_type)
        radius = layouts.bottle_radius(lay.bottle_type)
        # The grasp point on the live bottle (it may have rolled a little since reset).
        # Near the centre of mass (the grip must hold the bottle's weight while it is turned),
        # on the straight part of its side.
        span_c, span_h = _grasp_span_table()
        along = jnp.clip(st.grasp_along, span_c[lay.bottle_type] - span_h[lay.bottle_type],
                         span_c[lay.bottle_type] + span_h[lay.bottle_type])
        on_axis = centre + along * axis  # the body's z axis points at the neck
        grasp = on_axis.at[2].set(jnp.maximum(on_axis[2], top + tip_clearance(st.grasp_tilt)))
        # Pre-grasp on the entry approach's line through the bottle's axis: the open fingers
        # then straddle it while the hand rolls in to the grasp tilt.
        pre = on_axis - st.pre_distance * quat_to_mat(es.entry_quat)[:, 2]
        # Lifted just clear of the board (the rubric's lift), rolled back to the entry tilt: a
        # lying bottle held higher would put the wrist into the board above. The roll turns the
        # hand about the bottle's axis (the grasp point sits `delta` off it, along the
        # approach): about the grasp point the pads would drag the bottle along.
        delta = jnp.maximum(tip_clearance(st.grasp_tilt) - radius, 0.0)
        a_g, a_e = quat_to_mat(es.grasp_quat)[:, 2], quat_to_mat(es.entry_quat)[:, 2]
        lifted = es.start_pos + delta * (a_g - a_e) + jnp.array([0.0, 0.0, 1.0]) * st.lift_height
        # Placement: near the pick-up spot, kept clear of the cabinet wall on the wrist's side:
        # once upright the wrist reaches WRIST_BEHIND_TCP behind the grasp point along the final
        # approach, and the back-off takes it closer to the wall.
        x_c = layouts.cabinet_x(lay.environment, lay.cabinet)
        inner = world.CABINET_WIDTH / 2 - world.WALL_THICKNESS / 2 - 0.01
        margin = inner - (st.backoff + WRIST_BEHIND_TCP) * jnp.cos(st.approach_yaw) - WRIST_RADIUS
        place_x = es.pick_pos[0] + st.place_offset[0]
        place_x = jnp.where(es.neck_sign > 0, jnp.maximum(place_x, x_c - margin),
                            jnp.minimum(place_x, x_c + margin))
        place_y = es.pick_pos[1] + st.place_offset[1]
        # Closed loop on where the bottle sits in the grasp (it may creep): once upright, its
        # bottom will be (a + half_h) below the grasp point.
        tcp, _ = self._tcp(env_state)
        held = jnp.linalg.norm(centre - tcp) < half_h + 0.03
        a = jnp.where(held, (tcp - centre) @ axis, along)
        hover_z = top + half_h + jnp.clip(a, along - 0.01, along + 0.04) + st.lift_clearance
        hover = jnp.stack([place_x, place_y, hover_z])
        # Lowering: closed loop on the bottle's lowest point (from the live pose).
        horiz = jnp.sqrt(jnp.maximum(1.0 - axis[2] ** 2, 0.0))
        lowest = jnp.minimum(centre[2] - half_h * axis[2], centre[2] + half_h * axis[2]) - radius * horiz
        # Only while the bottle is really in the hand (a dropped bottle is not chased).
        place_z = jnp.clip(tcp[2] - (lowest - top) - PLACE_PRESS, es.start_pos[2] - 0.08, es.start_pos[2])
        place = es.start_pos.at[2].set(jnp.where(held, place_z, es.start_pos[2]))
        h = quat_to_mat(es.upright_quat)[:, 2]
        backoff = es.start_pos - st.backoff * h + jnp.array([0.0, 0.0, 0.01])
        rail_x = es.rail0[0] + st.rail_x_gain * (es.pick_pos[0] - es.rail0[0])
        # The shoulder a few cm lower while the hand works in the shelf: the forearm, coming
        # down from the elbow to the wrist, then clears the board above by more.
        low = jnp.stack([rail_x, es.rail0[1] - st.rail_z_drop])

        # The bottle may turn a little in the grasp while it is brought upright: aim the hand
        # so that the bottle's *measured* axis (in the hand frame) ends vertical.
        _, hand_mat = self._tcp(env_state)
        axis_in_hand = hand_mat.T @ axis
        v = quat_to_mat(es.upright_quat) @ axis_in_hand
        align = jnp.concatenate([1.0 + v[2:3], jnp.cross(v, jnp.array([0.0, 0.0, 1.0]))])
        align = align / jnp.linalg.norm(align)
        upright_quat = quat_mul(align, es.upright_quat)

        hold_pos, hold_quat = es.start_pos, es.start_quat
        o, c = GRIPPER_OPEN, jnp.maximum(radius - st.squeeze, 0.0)
        pos = jnp.stack([hold_pos, pre + st.aim_error, grasp, hold_pos, lifted, hover, place, hold_pos,
                         backoff, es.home_pos, hold_pos])
        quat = jnp.stack([hold_quat, es.entry_quat, es.grasp_quat, hold_quat, es.entry_quat,
                          upright_quat, upright_quat, hold_quat, hold_quat, es.home_quat,
                          hold_quat])
        rail = jnp.stack([es.rail0, low, low, low, low, low, low, low, low, es.rail0, es.rail0])
        grip = jnp.stack([o, o, o, c, c, c, c, o, o, o, o])
        return pos, quat, rail, grip

    # -- one control step -----------------------------------------------------------------------
    def step(self, es: ExpertState, env_state, rng: jax.Array):
        """One control step: (expert_state, env_state, rng) -> (action (10,), expert_state)."""
        facts = self.facts
        # Phase change first (the previous step finished the phase's motion and pause).
        finished = (es.t_phase >= es.duration + es.pause) & (es.phase < P["done"])
        nxt = jnp.where(finished, es.phase + 1, es.phase)
        # A failed grasp (nothing between the pads after the lift, or the bottle dropped while
        # it was turned) is retried from the approach, planned afresh on where it now lies.
        regrasp = (finished & ((es.phase == P["lift"]) | (es.phase == P["upright"]))
                   & ~self.holds_bottle(env_state) & (es.retries < MAX_RETRIES))
        nxt = jnp.where(regrasp, P["approach"], nxt)
        centre, axis = self._bottle(env_state)
        sx, gq, uq, eq = self._frames(es.style, axis)
        es = es._replace(
            neck_sign=jnp.where(regrasp, sx, es.neck_sign),
            grasp_quat=jnp.where(regrasp, gq, es.grasp_quat),
            entry_quat=jnp.where(regrasp, eq, es.entry_quat),
            upright_quat=jnp.where(regrasp, uq, es.upright_quat),
            pick_pos=jnp.where(regrasp, centre, es.pick_pos),
            retries=es.retries + regrasp.astype(jnp.int32),
        )
        duration, pause, left = self._draw_timing(rng, nxt, es.style.speed, es.pause_left)
        es = es._replace(
            phase=nxt,
            t_phase=jnp.where(finished, 0, es.t_phase),
            duration=jnp.where(finished, duration, es.duration),
            pause=jnp.where(finished, pause, es.pause),
            pause_left=jnp.where(finished, left, es.pause_left),
            start_pos=jnp.where(finished, es.cmd_pos, es.start_pos),
            start_quat=jnp.where(finished, es.cmd_quat, es.start_quat),
            start_rail=jnp.where(finished, es.cmd_rail, es.start_rail),
            start_grip=jnp.where(finished, es.cmd_grip, es.start_grip),
        )
        pos_t, quat_t, rail_t, grip_t = self._targets(es, env_state)
        k = es.phase
        tau = (es.t_phase + 1).astype(jnp.float32) / es.duration.astype(jnp.float32)
        f = min_jerk(tau)
        # Per component (across, along the shelf depth, height) and for the hand's orientation:
        # see APPROACH_LEAD / HOME_LEAD.
        lead = min_jerk(tau / APPROACH_LEAD)
        out, up = min_jerk(tau / HOME_LEAD), min_jerk((tau - HOME_LAG) / (1 - HOME_LAG))
        f_xy = jnp.where(k == P["home"], out, f)
        f_z = jnp.select([k == P["approach"], k == P["upright"], k == P["home"]],
                         [lead, f * (2 - f), up], f)
        f_q = jnp.select([k == P["approach"], k == P["home"]], [lead, up], f)
        bend = jnp.where(k == P["approach"], 4.0 * f * (1 - f), 0.0) * es.style.via
        pos = es.start_pos + jnp.stack([f_xy, f_xy, f_z]) * (pos_t[k] - es.start_pos) + bend
        # Tremor only where precision does not matter; it fades in and out with the motion.
        calm = (k == P["approach"]) | (k == P["upright"]) | (k == P["home"]) | (k == P["lift"])
        wave = jnp.sin(2 * np.pi * es.style.tremor_freq * es.t.astype(jnp.float32) * self.dt
                       + es.style.tremor_phase)
        pos = pos + jnp.where(calm, 4.0 * f * (1 - f), 0.0) * es.style.tremor_amp * wave
        quat = slerp(es.start_quat, quat_t[k], f_q)
        pos = pos.at[2].set(jnp.where(k == P["upright"], self._turn_height(env_state, pos, quat),
                                      pos[2]))
        rail = es.start_rail + f * (rail_t[k] - es.start_rail)
        grip = es.start_grip + f * (grip_t[k] - es.start_grip)

        model = self.world_model(env_state.layout)
        q = env_state.data.qpos.at[facts.rail_qpos].set(rail).at[facts.arm_qpos].set(es.q_arm)
        lay = env_state.layout
        x_c = layouts.cabinet_x(lay.environment, lay.cabinet)
        elbow_x = jnp.clip(pos[0] - es.neck_sign * ELBOW_ASIDE, x_c - ELBOW_REACH,
                           x_c + ELBOW_REACH)
        # Where the wall leaves the elbow less room aside, it stays higher instead (towards the
        # usual elbow-up posture): pulled low as well, it would turn the wrist's link6 capsule
        # into the wall.
        short = ELBOW_ASIDE - jnp.abs(elbow_x - pos[0])
        elbow = jnp.stack([elbow_x, pos[1],
                           layouts.board_top(lay.environment, lay.level) + ELBOW_HEIGHT + short])
        q = kinematics.solve_ik(facts, model, q, pos, quat_to_mat(quat), iters=self.ik_iters,
                                elbow=(elbow, jnp.array([1.0, 0.0, 1.0])), null_step=NULL_STEP)
        q_arm = q[facts.arm_qpos]
        # GHOST order is rails, arm, gripper (sims.facts.joint_groups checks it).
        action = jnp.concatenate([rail, q_arm, grip[None]]).astype(jnp.float32)
        es = es._replace(t_phase=es.t_phase + 1, t=es.t + 1, cmd_pos=pos, cmd_quat=quat,
                         cmd_rail=rail, cmd_grip=grip, q_arm=q_arm)
        return action, es

    def _turn_height(self, env_state, pos, quat):
        """The grasp point's height while the bottle is turned: `pos`'s, raised until the
        bottle (as it now sits in the hand, turned with the commanded orientation `quat`)
        clears its board, else lowered until the wrist clears the board above."""
        lay = env_state.layout
        top = layouts.board_top(lay.environment, lay.level)
        half_h = layouts.bottle_half_height(lay.bottle_type)
        radius = layouts.bottle_radius(lay.bottle_type)
        centre, axis = self._bottle(env_state)
        tcp, hand = self._tcp(env_state)
        cmd = quat_to_mat(quat) @ hand.T  # live hand frame -> commanded
        rel, b = cmd @ (centre - tcp), cmd @ axis
        horiz = jnp.sqrt(jnp.maximum(1.0 - b[2] ** 2, 0.0))
        lowest = rel[2] - half_h * jnp.abs(b[2]) - radius * horiz  # below the grasp point
        z_min = top + TURN_CLEARANCE - lowest
        wrist_up = jnp.maximum(-quat_to_mat(quat)[2, 2], 0.0)  # the wrist is behind, along -z
        ceiling = top + world.LEVEL_PITCH - world.BOARD_THICKNESS
        z_max = ceiling - ARM_CLEARANCE - WRIST_RADIUS - WRIST_BEHIND_TCP * wrist_up
        return jnp.maximum(jnp.minimum(pos[2], z_max), z_min)

    def done(self, es: ExpertState) -> jax.Array:
        """True once the expert has finished its final hold."""
        return (es.phase == P["done"]) & (es.t_phase >= es.duration)
