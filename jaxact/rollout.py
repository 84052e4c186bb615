"""Policies inside vmapped simulator episodes: N worlds, one jit, scored with the 0-4 rubric.

```python
from jaxact import policy, rollout
import sims
pol = policy.load("runs/quickstart", exec="chunk:10")
env = sims.make("bottle_recovery", image_size=None)
layouts = env.eval_layouts(0, 256, split="ood")
ep = rollout.run(pol, env, layouts, jax.random.PRNGKey(0))    # an Episodes of (256, ...) arrays
```

Semantics (pinned by tests): world i resets with `jax.random.split(rng, N)[i]`; then every
control step: observe -> policy -> `env.step`. The cameras render through the training path
(`env.observe_as_trained`: kinematics from qpos, at the training data's image size, then the
chain's resize inside the policy). An episode ends at its first stage 4 (as the paper's
evaluators stopped) or at the timeout (`env.episode_length` control steps); an ended world is
frozen, so divergence after a success cannot erase it.

Structure: the time loop is outside the vmap over worlds, so the schedule of queries is plain
control flow, not a per-world `lax.cond` (which under vmap runs both branches every step). A
`while_loop` over query blocks (it stops once every world has ended) holds a `scan` over the K
control steps of a block (K = 1 for `ensemble`, K for `chunk:K`): the policy and the cameras run
once per block, the K inner steps only emit targets and step the physics.
`latency_steps=L` delays each query's result by L control steps, as an asynchronous robot
would: the chunk queried at step q is absorbed at q + L without its first L actions, and until
then the robot executes what it had (or holds still at the episode's start).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Sequence

import jaxact  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxact import encodings, execution
from jaxact.policy import Policy, PolicyCore
from jaxact.spec import GHOST
import sims

STAGES = 4


class Episodes(NamedTuple):
    """Per-world outcomes (leading axis: worlds)."""

    score: jax.Array  # int32 0-4 (0 for a world whose physics diverged before its success)
    success: jax.Array  # bool: score 4
    stage_step: jax.Array  # (N, 4) int32: control steps until stage k+1 was first reached; -1 never
    steps: jax.Array  # int32: control steps until the episode ended
    upright_at_end: jax.Array  # bool: the bottle stands (within the rubric's tilt) at the end
    clamps: jax.Array  # (N, D) int32: envelope clamps per joint
    clamp_steps: jax.Array  # int32: control steps with at least one clamped joint
    contact_steps: jax.Array  # int32: control steps with an arm link inside shelf geometry
    upper_board_steps: jax.Array  # int32: ... inside the board above the bottle's level
    max_contact_depth: jax.Array  # f32 (m): the deepest such penetration (<= 0: none)
    diverged: jax.Array  # bool
    queries: jax.Array  # int32: network queries made while the episode ran
    final_qpos: jax.Array  # (N, nq)
    trajectories: jax.Array  # (R, T, nq) qpos of the recorded worlds at every control step


class _Track(NamedTuple):
    done: jax.Array
    steps: jax.Array
    stage_step: jax.Array
    clamp_steps: jax.Array
    contact_steps: jax.Array
    upper_board_steps: jax.Array
    max_depth: jax.Array
    queries: jax.Array
    success_diverged: jax.Array  # a world that succeeded, then diverged: keep its success


def _where_worlds(mask, new, old):
    """Per-world select over a batched pytree (mask (N,))."""
    def sel(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)
    return jax.tree_util.tree_map(sel, new, old)


def _new_track(n: int) -> _Track:
    return _Track(
        done=jnp.zeros(n, bool), steps=jnp.zeros(n, jnp.int32),
        stage_step=jnp.full((n, STAGES), -1, jnp.int32),
        clamp_steps=jnp.zeros(n, jnp.int32), contact_steps=jnp.zeros(n, jnp.int32),
        upper_board_steps=jnp.zeros(n, jnp.int32), max_depth=jnp.full(n, -jnp.inf),
        queries=jnp.zeros(n, jnp.int32), success_diverged=jnp.zeros(n, bool))


def _advance(env, states, action, track: _Track, t, steps: int, contacts: bool, clamped):
    """One control step of every live world (ended ones stay frozen) and the rubric's
    bookkeeping: stage times, the end of the episode, clamps, arm-shelf contacts."""
    live = ~track.done
    new_states = jax.vmap(env.step)(states, action)
    states = _where_worlds(live, new_states, states)
    stage = jnp.where(states.diverged, 0, states.score.stage)
    reached = (stage[:, None] >= jnp.arange(1, STAGES + 1)) & (track.stage_step < 0)
    stage_step = jnp.where(reached & live[:, None], t + 1, track.stage_step)
    ended = live & ((stage >= STAGES) | (t + 1 >= steps) | states.diverged)
    if contacts:
        c = jax.vmap(env.shelf_contacts)(states)
        contact_steps = track.contact_steps + (live & c.any)
        upper = track.upper_board_steps + (live & c.upper_board)
        depth = jnp.where(live, jnp.maximum(track.max_depth, c.max_depth), track.max_depth)
    else:
        contact_steps, upper, depth = track.contact_steps, track.upper_board_steps, track.max_depth
    track = track._replace(
        done=track.done | ended, steps=jnp.where(live, t + 1, track.steps),
        stage_step=stage_step, clamp_steps=track.clamp_steps + (live & clamped),
        contact_steps=contact_steps, upper_board_steps=upper, max_depth=depth)
    return states, track


def _episodes(env, states, track: _Track, clamps, traj) -> Episodes:
    stage = jnp.where(states.diverged, 0, states.score.stage)
    from sims import scoring  # the rubric's bottle frame and tilt threshold

    axis = jax.vmap(lambda s: scoring.bottle_frame(env.facts, s.data)[1])(states)
    upright = scoring.is_upright(axis)
    return Episodes(
        score=stage.astype(jnp.int32), success=stage >= STAGES, stage_step=track.stage_step,
        steps=track.steps, upright_at_end=upright & ~states.diverged,
        clamps=clamps, clamp_steps=track.clamp_steps,
        contact_steps=track.contact_steps, upper_board_steps=track.upper_board_steps,
        max_contact_depth=track.max_depth, diverged=states.diverged, queries=track.queries,
        final_qpos=states.data.qpos, trajectories=traj)


@functools.lru_cache(maxsize=16)
def _build(core: PolicyCore, env, steps: int, record: tuple[int, ...], latency: int,
           contacts: bool, flat: bool, snapshots: tuple[int, ...] = ()):
    """The jitted rollout of one static configuration (cached: every call with the same
    policy configuration, env and schedule shares one compilation). `snapshots`: control
    steps after which every world's whole env State is kept (None in the carry without them,
    so plain rollouts compile as before)."""
    mode = core.mode
    k = mode.k
    h = core.chunk
    if latency >= h:
        raise ValueError(f"latency_steps {latency} must be < the chunk length {h}")
    n_blocks = -(-steps // k)
    fifo_len = latency // k + 1  # chunks in flight: queried at most latency//k blocks ago
    absorb_at = latency % k  # position in the block where the delayed chunk lands
    rec = np.asarray(record, np.int32)
    snap_at = jnp.asarray(snapshots, jnp.int32)

    def snap(snaps, states, t):
        if snaps is None:
            return None
        hit = snap_at == t + 1  # (S,): the state after t + 1 control steps

        def keep(old, new):
            return jnp.where(hit.reshape((-1,) + (1,) * new.ndim), new[None], old)
        return jax.tree_util.tree_map(keep, snaps, states)

    def observe(states):
        return jax.vmap(lambda s: env.observe_as_trained(s, core.input_image_shape, core.cameras))(states)

    def lowdim(states):
        return {"state": jax.vmap(env.joint_state)(states)}

    emit = jax.vmap(core.emit, in_axes=(None, 0, 0))
    predict = jax.vmap(core.predict, in_axes=(None, 0, 0))
    absorb = jax.vmap(lambda c, ch: execution.absorb(c, ch, mode, jnp, delay=latency))

    def control_step(params, states, pcarry, track, t):
        live = ~track.done
        new_carry, action = emit(params, pcarry, lowdim(states))
        clamped = (new_carry["clamps"] != pcarry["clamps"]).any(-1)
        pcarry = _where_worlds(live, new_carry, pcarry)
        states, track = _advance(env, states, action, track, t, steps, contacts, clamped)
        return states, pcarry, track

    def block(params, carry, b):
        states, pcarry, track, fifo, traj, snaps = carry
        chunk = predict(params, pcarry, observe(states))
        fifo = jnp.concatenate([fifo[1:], chunk[None]])
        track = track._replace(queries=track.queries + ~track.done)

        def inner(c, pos):
            states, pcarry, track, fifo, snaps = c
            t = b * k + pos
            # The chunk queried latency steps ago lands now. A select, not a `lax.cond`: on a
            # GPU each conditional copies its predicate to the host and waits, once per control
            # step, and absorbing a chunk costs less than that wait.
            landing = (pos == absorb_at) & (t >= latency)
            pcarry = jax.tree_util.tree_map(lambda new, old: jnp.where(landing, new, old),
                                            absorb(pcarry, fifo[0]), pcarry)
            # Steps past the timeout (the last block's tail when k does not divide `steps`)
            # need no guard: every world ended at t + 1 == steps (`_advance`) and stays frozen.
            states, pcarry, track = control_step(params, states, pcarry, track, t)
            return (states, pcarry, track, fifo, snap(snaps, states, t)), states.data.qpos[rec]

        (states, pcarry, track, fifo, snaps), qpos = jax.lax.scan(
            inner, (states, pcarry, track, fifo, snaps), jnp.arange(k))
        traj = jax.lax.dynamic_update_slice_in_dim(traj, jnp.swapaxes(qpos, 0, 1), b * k, axis=1)
        return states, pcarry, track, fifo, traj, snaps

    def rollout(params, keys, layouts):
        n = keys.shape[0]
        states = jax.vmap(env.reset)(keys, layouts)
        pcarry = jax.vmap(core.init)(observe(states))
        d = pcarry["acc"].shape[-1]
        track = _new_track(n)
        fifo = jnp.zeros((fifo_len, n, h, d), jnp.float32)
        nq = states.data.qpos.shape[-1]
        traj = jnp.zeros((len(rec), n_blocks * k, nq), jnp.float32)
        snaps = None
        if snapshots:
            snaps = jax.tree_util.tree_map(
                lambda x: jnp.broadcast_to(x[None], (len(snapshots), *x.shape)), states)
        carry = (states, pcarry, track, fifo, traj, snaps)
        if flat:  # every block, no early exit (the reference schedule for tests)
            carry = jax.lax.fori_loop(0, n_blocks, lambda b, c: block(params, c, b), carry)
        else:
            def cond(bc):
                b, c = bc
                return (b < n_blocks) & ~jnp.all(c[2].done)
            _, carry = jax.lax.while_loop(cond, lambda bc: (bc[0] + 1, block(params, bc[1], bc[0])),
                                          (jnp.int32(0), carry))
        states, pcarry, track, _, traj, snaps = carry
        ep = _episodes(env, states, track, pcarry["clamps"], traj[:, :steps])
        return ep if snaps is None else (ep, snaps)

    return jax.jit(rollout)


def reset_keys(rng, n: int) -> jax.Array:
    """The reset key of each of n worlds: world i resets with split(rng, n)[i]."""
    return jax.random.split(rng, n)


def run(policy: Policy, env, layouts, rng, steps: int | None = None, record: Sequence[int] = (),
        latency_steps: int = 0, contacts: bool = True, keys=None, flat: bool = False,
        params=None) -> Episodes:
    """Roll `policy` in one world per layout (a batched `Layout`), all inside one jit.

    `steps` defaults to the env's timeout (`env.episode_length` control steps); `record`: world
    indices whose qpos at every control step come back in `Episodes.trajectories` (replayable
    into videos with `env.render_qpos`); `keys` overrides the reset keys (N, 2); `params`
    another checkpoint's params for the same configuration (no recompilation).
    """
    return _launch(policy, env, layouts, rng, steps, record, latency_steps, contacts, keys, flat,
                   params, None)


def run_with_snapshots(policy: Policy, env, layouts, rng, at: Sequence[int],
                       steps: int | None = None, latency_steps: int = 0, keys=None):
    """`run`, also keeping every world's whole env State after each control step in `at`:
    (Episodes, States stacked (len(at), N, ...)) -- the states a policy visited, to branch the
    simulation from (DAgger). A world that had ended before step a has its final state there
    (`Episodes.steps` <= a tells which)."""
    return _launch(policy, env, layouts, rng, steps, (), latency_steps, True, keys, False, None,
                   tuple(int(a) for a in at))


def precompile(policy: Policy, env, layouts, steps: int | None = None, latency_steps: int = 0,
               contacts: bool = True):
    """Compile, without running it, the program that `run(policy, env, layouts, rng, steps,
    latency_steps=..., contacts=...)` runs for these layouts' world count: it fills JAX's
    persistent compilation cache (a benchmark's warm phase). Returns `run_compiled(rng,
    params=None) -> Episodes`, that program on these layouts."""
    return _launch(policy, env, layouts, None, steps, (), latency_steps, contacts, None, False,
                   None, None, compile_only=True)


def _launch(policy, env, layouts, rng, steps, record, latency_steps, contacts, keys, flat,
            params, snapshots: tuple[int, ...] | None, compile_only: bool = False):
    """The checks and the call shared by `run`, `run_with_snapshots` (snapshots None) and
    `precompile`."""
    n = int(jax.tree_util.tree_leaves(layouts)[0].shape[0])
    steps = env.episode_length if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"rollout: steps must be >= 1, got {steps}")
    record = tuple(int(i) for i in record)
    bad = [i for i in record if not 0 <= i < n]
    if bad:
        raise ValueError(f"rollout: record indices {bad} out of range for {n} worlds")
    if latency_steps < 0:
        raise ValueError(f"rollout: latency_steps must be >= 0, got {latency_steps}")
    if snapshots is not None and (not snapshots or len(set(snapshots)) != len(snapshots)
                                  or any(not 1 <= a <= steps for a in snapshots)):
        raise ValueError(f"rollout: snapshot steps {list(snapshots)} must be distinct and in "
                         f"[1, {steps}]")
    fn = _build(policy.core, env, steps, record, int(latency_steps), bool(contacts), bool(flat),
                snapshots or ())
    if compile_only:
        placed = _shard(layouts, n)
        exe = fn.lower(policy.params, _shard(reset_keys(jax.random.PRNGKey(0), n), n),
                       placed).compile()

        def run_compiled(rng, params=None) -> Episodes:
            return exe(policy.params if params is None else params,
                       _shard(reset_keys(rng, n), n), placed)
        return run_compiled
    keys = reset_keys(rng, n) if keys is None else keys
    params = policy.params if params is None else params
    if sims.max_worlds(n) >= n:
        return fn(params, *_shard((keys, layouts), n))
    # CPU above sims.CPU_MAX_WORLDS: slices of worlds (sims.in_world_slices), every output with
    # the world axis first -- the recorded qpos are not, so recording needs one call.
    if record:
        raise ValueError(f"rollout: recording worlds {list(record)} of a {n}-world rollout on the "
                         f"CPU, above sims.CPU_MAX_WORLDS={sims.CPU_MAX_WORLDS} worlds a call: "
                         f"record them in a rollout of at most that many worlds")
    worlds_first = (lambda out: out) if snapshots is None else (
        lambda out: (out[0], jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out[1])))

    def one_slice(k, lay):  # each slice split over local devices, as one call would be
        return worlds_first(fn(params, *_shard((k, lay), int(k.shape[0]))))

    out = sims.in_world_slices(one_slice, n, keys, layouts)
    return worlds_first(out)


@functools.lru_cache(maxsize=8)
def _build_open_loop(env, steps: int, contacts: bool):
    """The jitted open-loop rollout: a fixed action plan per world, no policy and no cameras."""
    eps = encodings.get("eps", GHOST.rail_dims)

    def rollout(keys, layouts, plan, plan_state0, hold):
        n = keys.shape[0]
        states = jax.vmap(env.reset)(keys, layouts)
        s0 = jax.vmap(env.joint_state)(states)
        # The plan in the episode-wise frame: a - s0_plan + s0_world on the rail dims.
        rel = eps.encode_actions(plan, plan_state0, plan_state0)
        actions = jnp.where(hold[:, None, None], s0[:, None, :], eps.decode_actions(rel, s0, s0))
        t_plan = actions.shape[1]

        def body(bc):
            t, states, track = bc
            a = jax.lax.dynamic_index_in_dim(actions, jnp.minimum(t, t_plan - 1), 1, False)
            states, track = _advance(env, states, a, track, t, steps, contacts,
                                     jnp.zeros(n, bool))
            return t + 1, states, track

        _, states, track = jax.lax.while_loop(
            lambda bc: (bc[0] < steps) & ~jnp.all(bc[2].done), body,
            (jnp.int32(0), states, _new_track(n)))
        return _episodes(env, states, track, jnp.zeros(s0.shape, jnp.int32),
                         jnp.zeros((0, steps, states.data.qpos.shape[-1]), jnp.float32))

    return jax.jit(rollout)


def open_loop(env, layouts, keys, plan=None, plan_state0=None, hold=None,
              steps: int | None = None, contacts: bool = True) -> Episodes:
    """Reference rows of an evaluation, scored like a policy (same resets, rubric, contacts).

    World i replays `plan[i]` ((N, T, D) absolute joint targets recorded in a demonstration
    whose first state was `plan_state0[i]`) open-loop in the episode-wise frame: its rail
    targets are shifted by the difference of the start states, and the last target is held
    past the plan's end. Worlds with `hold[i]` (all of them without a plan) hold their start
    pose instead: the floor. Every static shape shares one compilation.
    """
    n = int(keys.shape[0])
    steps = env.episode_length if steps is None else int(steps)
    if plan is None:
        plan = np.zeros((n, 1, GHOST.state_dim), np.float32)
        plan_state0 = np.zeros((n, GHOST.state_dim), np.float32)
        hold = np.ones(n, bool)
    hold = np.zeros(n, bool) if hold is None else np.asarray(hold, bool)
    plan = jnp.asarray(plan, jnp.float32)
    plan_state0 = jnp.asarray(plan_state0, jnp.float32)
    if (plan.ndim != 3 or plan.shape[0] != n or plan_state0.shape != (n, plan.shape[-1])
            or hold.shape != (n,)):
        raise ValueError(f"open_loop: plan must be (N={n}, T, D) with plan_state0 (N, D) and "
                         f"hold (N,); got {plan.shape}, {plan_state0.shape}, {hold.shape}")
    fn = _build_open_loop(env, steps, bool(contacts))
    args = _shard((keys, layouts, plan, plan_state0, jnp.asarray(hold)), n)
    return fn(*args)

def _shard(tree, n: int):
    """Split the world axis over this host's devices when it divides evenly."""
    devices = jax.local_devices()
    if len(devices) == 1 or n % len(devices):
        return tree
    sharding = NamedSharding(Mesh(np.asarray(devices), ("worlds",)), P("worlds"))
    return jax.device_put(tree, sharding)


def to_numpy(ep: Episodes) -> dict[str, Any]:
    return {k: np.asarray(v) for k, v in ep._asdict().items()}
