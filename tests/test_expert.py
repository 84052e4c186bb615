"""The scripted expert on real MJX (CPU): full episodes on fixed layouts, scored by the rubric.

One vmapped rollout of 4 worlds (ID in A, ID in B, an OOD level, the OOD cabinet with the unseen
bottle type) is compiled once and shared with tests/test_collect.py (same env, expert and shapes).
"""

import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp

from sims import collect, layouts, world
from sims import expert as ex

B = 4


@pytest.fixture(scope="session")
def env():
    return sims.make("bottle_recovery", image_size=None)


@pytest.fixture(scope="session")
def bot(env):
    return collect.expert_for(env)


def _stack(ls):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ls)


@pytest.fixture(scope="session")
def fixed_layouts():
    return _stack([
        layouts.make_layout(0, 0, 1, 0, -0.12, 0.1, start_dx=0.03),  # ID, env A, neck +X
        layouts.make_layout(1, 2, 3, 1, 0.20, np.pi - 0.2, start_dz=0.01),  # ID, env B, neck -X
        layouts.make_layout(0, 1, 5, 0, 0.0, -0.4, start_dx=-0.04),  # OOD level
        layouts.make_layout(1, world.OOD_CABINET, 2, world.OOD_BOTTLE_TYPES[0], 0.05,
                            np.pi + 0.45),  # OOD cabinet, unseen bottle type
    ])


@pytest.fixture(scope="session")
def rollout(env, bot, fixed_layouts):
    keys = collect.episode_keys_for(123, 0, B)
    steps = bot.max_steps + collect.TAIL_STEPS
    return jax.device_get(collect.run_episodes(env, bot, keys, fixed_layouts, steps))


def test_expert_scores_4_on_fixed_id_and_ood_layouts(rollout):
    assert not np.asarray(rollout.diverged).any()
    np.testing.assert_array_equal(np.asarray(rollout.final_stage), [4] * B)
    # ... and it got there by the time it declared itself done (what collect records).
    for j in range(B):
        done = np.asarray(rollout.done[j])
        assert done.any()
        assert rollout.stage[j][int(np.argmax(done))] == 4


def test_phases_run_in_order_and_stages_follow(rollout):
    for j in range(B):
        ph = np.asarray(rollout.phase[j])
        seen = ph[np.r_[True, np.diff(ph) != 0]]
        assert seen[0] == ex.P["wait"] and seen[-1] == ex.P["done"]
        assert (np.diff(seen) == 1).all(), seen  # no regrasp needed on these layouts
        st = np.asarray(rollout.stage[j])
        assert (np.diff(st) >= 0).all()
        # Grasped during the lift, upright before it is put down, on the shelf before release.
        first = {s: int(np.argmax(st >= s)) for s in (1, 2, 3)}
        assert ph[first[1]] in (ex.P["close"], ex.P["lift"])
        assert ph[first[2]] == ex.P["upright"]
        assert ph[first[3]] in (ex.P["upright"], ex.P["place"])


def test_actions_are_smooth_and_within_joint_limits(env, rollout):
    a = np.asarray(rollout.action)
    lo, hi = env.ctrl_range[:, 0], env.ctrl_range[:, 1]
    assert (a >= lo - 1e-6).all() and (a <= hi + 1e-6).all()
    # A human operator's targets move continuously: no arm target jumps > 0.1 rad per step.
    assert np.abs(np.diff(a[:, :, 2:9], axis=1)).max() < 0.1
    # The robot follows: the joints stay near the command (no runaway). The wrist joints
    # (12 N m) lag the fastest wrist turns by up to ~0.4 rad; on average it is far less.
    s = np.asarray(rollout.state)
    lag = np.abs(s[:, 1:, 2:9] - a[:, :-1, 2:9])
    assert lag.max() < 0.6 and lag.mean() < 0.05


def test_rails_move_little_x_and_some_z(rollout):
    """As in the paper's data: X barely moves within an episode, Z varies a few cm at most."""
    s = np.asarray(rollout.state)
    dx = np.abs(s[:, :, 0] - s[:, :1, 0]).max(axis=1)
    dz = np.abs(s[:, :, 1] - s[:, :1, 1]).max(axis=1)
    assert (dx < 0.07).all() and (dz < 0.06).all()


def test_styles_differ_between_seeds_and_repeat_for_a_seed():
    a = ex.sample_style(jax.random.PRNGKey(7))
    b = ex.sample_style(jax.random.PRNGKey(7))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    many = jax.vmap(ex.sample_style)(jax.random.split(jax.random.PRNGKey(8), 64))
    lo, hi = ex.SPEED_RANGE
    speed = np.asarray(many.speed)
    assert len(set(np.round(speed, 6))) == 64 and ((speed >= lo) & (speed <= hi)).all()
    along = np.asarray(many.grasp_along)
    assert along.min() >= ex.GRASP_ALONG[0] and along.max() <= ex.GRASP_ALONG[1]
    # Some operators re-centre the carriage on X, most leave it (as in the paper's data).
    moves = np.asarray(many.rail_x_gain) > 0
    assert 0 < moves.sum() < 64


def test_episodes_of_one_batch_differ_in_timing(rollout):
    """Demonstrations vary: the four episodes change phase at different steps."""
    starts = []
    for j in range(B):
        ph = np.asarray(rollout.phase[j])
        starts.append(tuple(int(np.argmax(ph == p)) for p in range(1, ex.N_PHASES)))
    assert len(set(starts)) == B


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = ex.quat_to_mat(jnp.asarray(q, jnp.float32))
        q2 = np.asarray(ex.mat_to_quat(m))
        np.testing.assert_allclose(np.abs(q2 @ q), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.asarray(m) @ np.asarray(m).T, np.eye(3), atol=1e-5)
    q0 = jnp.array([1.0, 0, 0, 0])
    q1 = jnp.array([np.cos(0.5), 0, 0, np.sin(0.5)])  # 1 rad about z
    mid = np.asarray(ex.slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, [np.cos(0.25), 0, 0, np.sin(0.25)], atol=1e-6)


def test_tip_clearance_keeps_the_open_fingertips_off_the_board(env):
    """The grasp-height floor against the real finger geometry (MuJoCo kinematics of the open
    hand): at small tilts the lowest fingertip point sits TIP_MARGIN above the board, the floor
    grows with the tilt and is capped at TIP_CLEARANCE_MAX."""
    import mujoco

    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = env._home  # gripper open
    mujoco.mj_kinematics(m, d)
    tcp, rot = d.site_xpos[env.tcp_site_id], d.site_xmat[env.tcp_site_id].reshape(3, 3)
    tips = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("tip_left", "tip_right")]
    offsets = [rot.T @ (d.geom_xpos[g] - tcp) for g in tips]  # in the hand frame
    radius = float(m.geom_size[tips[0], 0])
    floors = []
    for deg in (0.0, 2.0, 4.0, 8.0, 12.0):
        tilt = np.radians(deg)
        # Grasp frame: x along the bottle (world -X), approach z down tilted towards +Y.
        z = np.array([0.0, np.sin(tilt), -np.cos(tilt)])
        x = np.array([-1.0, 0.0, 0.0])
        hand = np.stack([x, np.cross(z, x), z], axis=1)
        lowest = min((hand @ o)[2] for o in offsets) - radius  # below the grasp point
        floor = float(ex.tip_clearance(jnp.float32(tilt)))
        floors.append(floor)
        if floor < ex.TIP_CLEARANCE_MAX - 1e-6:
            np.testing.assert_allclose(floor + lowest, ex.TIP_MARGIN, atol=5e-4, err_msg=f"{deg} deg")
        else:
            assert floor == pytest.approx(ex.TIP_CLEARANCE_MAX)  # the fingertip may touch the board
    assert np.all(np.diff(floors) >= 0) and floors[0] < floors[-1]


def test_the_expert_takes_over_mid_episode_and_still_finishes(env, bot, fixed_layouts):
    """DAgger's labeller (Expert.resume): every SEG control steps a fresh expert of another
    style takes over from the state the last one left (approaching, with the bottle between
    open pads, in a closed hand, upright in the hand...), planning from the live hand pose and
    grasp; the chain still completes the task on every layout, and where the bottle stands
    released it declines. (The two ID layouts of the fixed four: the OOD cabinet's, whose approach
    restarts at every takeover, needs seven segments; RESULTS.md has that chain too.)"""
    SEG = 120  # one compiled branch length serves every segment
    n = 2
    keys = collect.episode_keys_for(321, 0, n)
    lay = jax.tree_util.tree_map(lambda x: x[:n], fixed_layouts)
    starts = jax.jit(jax.vmap(env.reset))(jax.vmap(lambda k: collect.episode_keys(k)[0])(keys), lay)
    state, done, chosen = starts, np.zeros(n, bool), []
    arm = list(env.facts.arm_qpos)
    for seg in range(5):
        traj, able, state_next = collect.run_branches(
            env, bot, collect.episode_keys_for(1000 + seg, 0, n), state, starts, SEG,
            final_state=True)
        traj = jax.device_get(traj)
        # Where it declines (the bottle stands released, not yet counted stable), the world
        # holds still: waiting is all that is left.
        took = ~done & np.asarray(able)
        assert not np.asarray(traj.diverged).any()
        chosen += [ex.PHASES[k] for k in np.asarray(traj.phase)[took, 0]]
        # Its first command continues from where the arm was: no jump in the targets.
        np.testing.assert_allclose(np.asarray(traj.action)[took, 0, 2:9],
                                   np.asarray(state.data.qpos)[took][:, arm], atol=0.05)
        done |= np.asarray(traj.final_stage) == 4
        state = state_next
        if done.all():
            break
    assert done.all(), (np.asarray(traj.final_stage), chosen)
    assert chosen[:n] == ["approach"] * n  # at the start: a fresh approach
    assert {"close", "lift", "place"} & set(chosen), chosen  # it took over in the hand too
    # Where the bottle now stands released, it only backs off (hand still around the bottle)
    # or declines (hand away): it never grasps a placed bottle again.
    es, able = jax.vmap(lambda s, s0: bot.resume(s, jax.random.PRNGKey(0), s0))(state, starts)
    phase = np.asarray(es.phase)
    assert all(ex.PHASES[k] == "backoff" for k in phase[np.asarray(able)]), phase
