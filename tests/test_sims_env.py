"""Real-MJX tests of the bottle-recovery env on CPU (small batches, short horizons).

One batched reset and one batched step (batch B) are compiled once per session and shared, so
every physics test runs through the same two programs.
"""

import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxact.spec import GHOST
from sims import kinematics as kin
from sims import layouts, scoring, world

B = 4


@pytest.fixture(scope="session")
def env():
    return sims.make("bottle_recovery", image_size=None)


@pytest.fixture(scope="session")
def fns(env):
    return {
        "reset": jax.jit(jax.vmap(env.reset)),
        "step": jax.jit(jax.vmap(env.step)),
        "ik": jax.jit(jax.vmap(lambda lay, q, p: kin.solve_ik(
            env.facts, env.world_model(lay), q, p, kin.grasp_frame((0, 0, -1), (0, 1, 0))))),
        "tcp": jax.jit(jax.vmap(lambda lay, q: kin.tcp_pose(env.facts, env.world_model(lay), q)[0])),
        "kin": jax.jit(jax.vmap(lambda lay, d: mjx.kinematics(env.world_model(lay), d))),
        "flags": jax.jit(jax.vmap(lambda lay, d: scoring.stage_flags(env.facts, d, lay))),
    }


def _stack(ls):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ls)


@pytest.fixture(scope="session")
def four_layouts():
    """ID in A, ID in B, an OOD level, the OOD cabinet with the unseen bottle type."""
    return _stack([
        layouts.make_layout(0, 0, 1, 0, -0.12, 0.1, start_dx=0.03),
        layouts.make_layout(1, 2, 3, 1, 0.20, np.pi - 0.2, start_dz=0.01),
        layouts.make_layout(0, 1, 5, 0, 0.0, 0.0, start_dx=-0.04),
        layouts.make_layout(1, world.OOD_CABINET, 2, world.OOD_BOTTLE_TYPES[0], 0.05, 0.2),
    ])


def _hold(env, state):
    return jax.vmap(env.joint_state)(state)


def _run(fns, state, actions):
    for a in actions:
        state = fns["step"](state, a)
    return state


def _keys(seed):
    return jax.random.split(jax.random.PRNGKey(seed), B)


def test_joint_order_matches_spec(env):
    m = env.mj_model
    assert tuple(env.joint_names) == GHOST.joint_names
    assert [m.joint(int(i)).name for i in env.joint_ids] == list(GHOST.joint_names)
    # Actuator k drives joint k of the spec, so action component k is joint k's target.
    assert list(m.actuator_trnid[env.actuator_ids, 0]) == list(env.joint_ids)
    assert env.ft_ids.shape == (6,)
    assert set(env.camera_ids) == set(GHOST.cameras)
    assert env.substeps * env.physics_dt == pytest.approx(1.0 / GHOST.fps)


def test_each_action_component_moves_its_own_joint(env, fns, four_layouts):
    state0 = fns["reset"](_keys(0), four_layouts)
    hold = _hold(env, state0)
    # Small moves, so the hand stays clear of the boards above and below (real contacts).
    deltas = np.array([0.05, 0.03, 0.06, 0.06, 0.06, 0.06, 0.06, 0.06, 0.06, -0.02])
    for start in range(0, 10, B):
        joints = [(start + w) % 10 for w in range(B)]
        action = hold.at[jnp.arange(B), jnp.asarray(joints)].add(jnp.asarray(deltas[joints]))
        end = _run(fns, state0, [action] * 40)
        moved = np.asarray(_hold(env, end) - hold)
        for w, j in enumerate(joints):
            assert moved[w, j] == pytest.approx(deltas[j], abs=0.25 * abs(deltas[j])), (w, j, moved[w])
            others = np.delete(moved[w], j)
            assert np.abs(others).max() < 0.2 * abs(deltas[j]), (w, j, moved[w])


def test_deterministic(env, fns, four_layouts):
    def rollout():
        s = fns["reset"](_keys(3), four_layouts)
        a = _hold(env, s).at[:, 2].add(0.1)
        return _run(fns, s, [a] * 15)

    s1, s2 = rollout(), rollout()
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_vmap_over_layouts_equals_per_layout_runs(env, fns, four_layouts):
    """World i of a batch of different layouts evolves exactly as when the whole batch is
    layout i: nothing leaks between worlds and each world really uses its own layout."""
    keys = _keys(5)

    def rollout(lay, ks):
        s = fns["reset"](ks, lay)
        a = _hold(env, s).at[:, 3].add(0.1).at[:, 9].set(0.01)
        return _run(fns, s, [a] * 12)

    mixed = rollout(four_layouts, keys)
    for i in range(B):
        alone = rollout(jax.tree_util.tree_map(lambda x: jnp.stack([x[i]] * B), four_layouts),
                        jnp.stack([keys[i]] * B))
        for x, y in zip(jax.tree_util.tree_leaves(mixed), jax.tree_util.tree_leaves(alone)):
            np.testing.assert_allclose(np.asarray(x)[i], np.asarray(y)[0], rtol=1e-5, atol=1e-5)
    # Different layouts really are different worlds (board heights, bottle types).
    z = np.asarray(mixed.data.xpos[:, env.bottle_body_id, 2])
    assert len(set(np.round(z, 3))) == B


def test_dropped_bottle_comes_to_rest_on_its_shelf(env, fns, four_layouts):
    lay = four_layouts._replace(bottle_pos=four_layouts.bottle_pos.at[:, 2].add(0.05))
    s = fns["reset"](_keys(1), lay)
    s = _run(fns, s, [_hold(env, s)] * 60)  # 1.2 s
    b = env.bottle_body_id
    top = np.asarray(jax.vmap(layouts.board_top)(lay.environment, lay.level))
    r = np.asarray(layouts.bottle_radius(lay.bottle_type))
    z = np.asarray(s.data.xpos[:, b, 2])
    # Lying on its side: the axis is one radius above the board (soft contact: ~1 mm sink).
    np.testing.assert_allclose(z, top + r, atol=2.5e-3)
    v = np.asarray(s.data.qvel[:, env.bottle_dof_id:env.bottle_dof_id + 6])
    assert np.abs(v).max() < 0.02
    assert not np.asarray(s.diverged).any()


def test_standing_bottle_stays_upright_on_its_feet(env, fns, four_layouts):
    """A bottle set down upright (2 cm drop) stands: the rubric's upright/on-shelf flags hold."""
    top = jax.vmap(layouts.board_top)(four_layouts.environment, four_layouts.level)
    half_h = jnp.asarray([world.BOTTLE_TYPES[int(t)].height / 2 for t in four_layouts.bottle_type])
    s = fns["reset"](_keys(2), four_layouts)
    q = s.data.qpos
    bq = env.bottle_qpos_id
    q = q.at[:, bq + 2].set(top + half_h + 0.02).at[:, bq + 3:bq + 7].set(jnp.array([1.0, 0, 0, 0]))
    s = s._replace(data=s.data.replace(qpos=q))
    s = _run(fns, s, [_hold(env, s)] * 60)
    f = fns["flags"](four_layouts, s.data)
    assert np.asarray(f.upright).all() and np.asarray(f.on_shelf).all() and np.asarray(f.at_rest).all()
    assert not np.asarray(f.grasped).any()


@pytest.fixture(scope="session")
def grasp_run(env, fns, four_layouts):
    """Scripted top-down grasp with IK waypoints: approach at the level's height, descend, close,
    lift 8 cm, hold 2 s. Returns the states after each phase."""
    lay = four_layouts
    s = fns["reset"](_keys(4), lay)
    bp = lay.bottle_pos
    home_tcp = fns["tcp"](lay, s.data.qpos)
    waypoints = [home_tcp.at[:, 0].set(bp[:, 0]), bp.at[:, 2].add(0.07), bp, bp,
                 bp.at[:, 2].add(0.08), bp.at[:, 2].add(0.08)]
    grip = [mjcf_open(), mjcf_open(), mjcf_open(), 0.0, 0.0, 0.0]
    steps = [40, 40, 30, 25, 40, 100]  # the last phase: 100 steps = 2 s of holding
    q_from, out = s.data.qpos, {"reset": s}
    for name, wp, g, n in zip(["over", "above", "at", "closed", "lifted", "held"], waypoints, grip, steps):
        q_to = fns["ik"](lay, q_from, wp)
        for i in range(n):
            frac = min(1.0, (i + 1) / (0.7 * n))
            a = q_from[:, env.qpos_ids] + frac * (q_to[:, env.qpos_ids] - q_from[:, env.qpos_ids])
            s = fns["step"](s, a.at[:, 9].set(g))
        out[name] = s
        q_from = q_to
    out["layout"] = lay
    return out


def mjcf_open():
    from sims import mjcf

    return mjcf.GRIPPER_OPEN


def test_grasp_and_lift_holds_for_two_seconds(env, fns, grasp_run):
    lay, b = grasp_run["layout"], env.bottle_body_id
    z0 = np.asarray(grasp_run["reset"].data.xpos[:, b, 2])
    lifted = np.asarray(grasp_run["lifted"].data.xpos[:, b, 2])
    held = np.asarray(grasp_run["held"].data.xpos[:, b, 2])
    np.testing.assert_array_less(z0 + 0.06, lifted)  # lifted ~8 cm with the hand
    np.testing.assert_allclose(held, lifted, atol=0.01)  # no drop over 2 s
    tcp = np.asarray(fns["tcp"](lay, grasp_run["held"].data.qpos))
    np.testing.assert_allclose(np.asarray(grasp_run["held"].data.xpos[:, b]), tcp, atol=0.015)
    f = fns["flags"](lay, grasp_run["held"].data)
    assert np.asarray(f.grasped).all()
    assert (np.asarray(grasp_run["held"].score.stage) == 1).all()
    assert not np.asarray(grasp_run["held"].diverged).any()
    # The wrist F/T sees the held load: hand + fingers + bottle weight along gravity.
    ft = np.asarray(jax.vmap(env.observe)(grasp_run["held"])["ft"])
    masses = np.array([world.BOTTLE_TYPES[int(t)].mass for t in lay.bottle_type])
    sub = env.mj_model.body_subtreemass[env.hand_body_id]  # hand + fingers (the bottle is a free body)
    np.testing.assert_allclose(np.linalg.norm(ft[:, :3], axis=1), 9.81 * (sub + masses), rtol=0.1)


def test_grasp_flag_near_misses(env, fns, grasp_run):
    """Closed on the bottle but not lifted, or fingers open, is not 'grasped'."""
    lay = grasp_run["layout"]
    assert not np.asarray(fns["flags"](lay, grasp_run["closed"].data).grasped).any()  # on the board
    assert not np.asarray(fns["flags"](lay, grasp_run["at"].data).grasped).any()  # fingers open
    held = grasp_run["held"].data
    # Shift the bottle 1.5 cm along the fingers' axis (world Y): only one pad would touch.
    moved = held.replace(xpos=held.xpos.at[:, env.bottle_body_id, 1].add(0.015))
    assert not np.asarray(fns["flags"](lay, moved).grasped).any()


def test_nonfinite_world_is_flagged_frozen_and_isolated(env, fns, four_layouts):
    s = fns["reset"](_keys(6), four_layouts)
    a = _hold(env, s).at[:, 4].add(0.2)
    clean = _run(fns, s, [a] * 3)
    bad_a = a.at[2, 3].set(jnp.nan)
    s_bad = _run(fns, s, [a, bad_a, a])
    d = np.asarray(s_bad.diverged)
    assert d.tolist() == [False, False, True, False]
    # World 2 is frozen at its last finite state (after the first step) and stays finite.
    after_one = fns["step"](s, a)
    np.testing.assert_array_equal(np.asarray(s_bad.data.qpos[2]), np.asarray(after_one.data.qpos[2]))
    assert np.isfinite(np.asarray(s_bad.data.qpos)).all()
    # The other worlds are exactly as in the clean run.
    for w in (0, 1, 3):
        np.testing.assert_array_equal(np.asarray(s_bad.data.qpos[w]), np.asarray(clean.data.qpos[w]))
    # A diverged world scores 0 whatever stage it had reached.
    forged = s_bad._replace(score=s_bad.score._replace(stage=jnp.array([1, 2, 3, 4])))
    assert np.asarray(jax.vmap(env.episode_score)(forged)).tolist() == [1, 2, 0, 4]


def test_observe_shapes_without_images(env, fns, four_layouts):
    s = fns["reset"](_keys(7), four_layouts)
    obs = jax.vmap(env.observe)(s)
    assert set(obs) == {"state", "ft"}
    assert obs["state"].shape == (B, 10) and obs["ft"].shape == (B, 6)
    np.testing.assert_allclose(np.asarray(obs["state"][:, :2]), np.asarray(four_layouts.rail_start), atol=1e-6)


def _bottle_pose(env, s, lay, tilt_deg=0.0, lift=0.0, gripper=None):
    """A hand-made state: the bottle upright (tilted about X), its lowest point `lift` above
    the board; optionally the gripper opening set. Kinematics recomputed from qpos."""
    top = jax.vmap(layouts.board_top)(lay.environment, lay.level)
    r = layouts.bottle_radius(lay.bottle_type)
    half_h = jnp.asarray([world.BOTTLE_TYPES[int(t)].height / 2 for t in lay.bottle_type])
    th = np.radians(tilt_deg)
    # Lowest rim point of a tilted cylinder: centre - half_h cos - r sin.
    zc = top + lift + half_h * np.cos(th) + r * np.sin(th)
    bq = env.bottle_qpos_id
    q = s.data.qpos.at[:, bq + 2].set(zc)
    q = q.at[:, bq + 3:bq + 7].set(jnp.array([np.cos(th / 2), np.sin(th / 2), 0.0, 0.0]))
    if gripper is not None:
        q = q.at[:, env.qpos_ids[9]].set(gripper).at[:, env.mirror_qpos_id].set(gripper)
    return s.data.replace(qpos=q)


def test_upright_and_on_shelf_flags_and_near_misses(env, fns, four_layouts):
    s = fns["reset"](_keys(8), four_layouts)
    lay = four_layouts
    flags = lambda **kw: fns["flags"](lay, fns["kin"](lay, _bottle_pose(env, s, lay, **kw)))  # noqa: E731
    f = flags(tilt_deg=0.0, lift=0.0)
    assert np.asarray(f.upright).all() and np.asarray(f.on_shelf).all()
    f = flags(tilt_deg=10.0, lift=0.0)
    assert np.asarray(f.upright).all() and np.asarray(f.on_shelf).all()
    f = flags(tilt_deg=20.0, lift=0.0)  # past the 15 deg limit
    assert not np.asarray(f.upright).any() and not np.asarray(f.on_shelf).any()
    f = flags(tilt_deg=0.0, lift=0.015)  # hovering 1.5 cm over the board
    assert np.asarray(f.upright).all() and not np.asarray(f.on_shelf).any()
    f = flags(tilt_deg=0.0, lift=-0.015)  # sunk into the board: not "on" it either
    assert not np.asarray(f.on_shelf).any()
    f = flags(tilt_deg=180.0, lift=0.0)  # standing on its neck is not upright
    assert not np.asarray(f.upright).any()


def test_released_flag_and_near_miss(env, fns, four_layouts):
    s = fns["reset"](_keys(9), four_layouts)
    lay = four_layouts
    r = np.asarray(layouts.bottle_radius(lay.bottle_type))
    open_q = jnp.asarray(r + scoring.RELEASE_MARGIN / 2 + 0.002)
    barely = jnp.asarray(r + scoring.RELEASE_MARGIN / 2 - 0.002)
    f_open = fns["flags"](lay, fns["kin"](lay, _bottle_pose(env, s, lay, gripper=open_q)))
    f_barely = fns["flags"](lay, fns["kin"](lay, _bottle_pose(env, s, lay, gripper=barely)))
    assert np.asarray(f_open.released).all()
    assert not np.asarray(f_barely.released).any()


def test_eval_sets_and_sampling(env):
    """The env's evaluation sets are sims.layouts' (tested in tests/test_sims_layouts.py)."""
    for mine, theirs in ((env.eval_grid("ood", seed=2, ood="levels"), layouts.eval_grid("ood", "B", 2, "levels")),
                         (env.eval_layouts(3, 16, "ood", ood="cabinet"), layouts.eval_layouts(3, 16, "ood", "B", "cabinet")),
                         (env.offset_sweep(2)[0], layouts.offset_sweep(2)[0])):
        for x, y in zip(mine, theirs):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert env.eval_grid("id").level.shape == (4 * 36,)
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    ids = jax.vmap(lambda k: env.sample_layout(k, "id", "A"))(keys)
    assert set(np.asarray(ids.cabinet).tolist()) <= set(world.ID_CABINETS)
    assert set(np.asarray(ids.level).tolist()) == set(world.ID_LEVELS)
    assert set(np.asarray(ids.bottle_type).tolist()) == set(world.ID_BOTTLE_TYPES)
    # Start positions cluster per level (Fig. 4): within ~3 cm of the level's working height.
    zc = np.asarray(jax.vmap(layouts.working_rail_z)(ids.environment, ids.level))
    assert np.abs(np.asarray(ids.rail_start[:, 1]) - zc).max() <= 2 * layouts.START_Z_SIGMA + 1e-6
    assert np.abs(np.asarray(ids.rail_start[:, 0] - ids.bottle_pos[:, 0])).max() <= layouts.START_X_SPREAD + 1e-6
    oods = jax.vmap(lambda k: env.sample_layout(k, "ood", None))(keys)
    lv, cab = np.asarray(oods.level), np.asarray(oods.cabinet)
    assert ((cab == world.OOD_CABINET) | np.isin(lv, world.OOD_LEVELS)).all()
    assert set(np.asarray(oods.environment).tolist()) == {0, 1}
    with pytest.raises(ValueError, match="split"):
        env.sample_layout(keys[0], "train")
    with pytest.raises(ValueError, match="environment"):
        env.sample_layout(keys[0], "id", "C")


def test_observe_renders_camera_images(env, fns, four_layouts):
    pytest.importorskip("sims.render")
    cam_env = sims.make("bottle_recovery", image_size=32, cameras=("head_left", "wrist"))
    s = fns["reset"](_keys(7), four_layouts)
    obs = jax.jit(jax.vmap(cam_env.observe))(s)
    assert set(obs["images"]) == {"head_left", "wrist"}
    for img in obs["images"].values():
        assert img.shape == (B, 32, 32, 3) and img.dtype == jnp.uint8
        assert np.asarray(img).reshape(B, -1).std(axis=1).min() > 5  # a scene, not a flat colour
    # Worlds differ (layouts differ), so their head images differ.
    head = np.asarray(obs["images"]["head_left"]).astype(int)
    assert np.abs(head[0] - head[1]).mean() > 1


def test_observe_as_trained_renders_exactly_like_the_dataset(env, fns, four_layouts):
    """Frames of a moving arm (where `observe`'s geom poses lag the qpos by a substep) equal
    `collect.render_fn`'s re-render of the same qpos and layout, byte for byte."""
    from sims import collect

    s = fns["reset"](_keys(11), four_layouts)
    s = _run(fns, s, [_hold(env, s).at[:, 3].add(0.3).at[:, 0].add(0.05)] * 3)
    obs = jax.jit(jax.vmap(lambda st: env.observe_as_trained(st, 16)))(s)
    sim = {"qpos": s.data.qpos, **{"layout_" + f: getattr(s.layout, f) for f in collect.LAYOUT_FIELDS}}
    frames = np.asarray(jax.jit(collect.render_fn(16))(sim))
    assert set(obs["images"]) == set(GHOST.cameras)
    for i, cam in enumerate(GHOST.cameras):
        img = np.asarray(obs["images"][cam])
        assert img.shape == (B, 16, 16, 3) and img.dtype == np.uint8
        np.testing.assert_array_equal(img, frames[:, i])
    np.testing.assert_array_equal(np.asarray(obs["state"]), np.asarray(_hold(env, s)))
    np.testing.assert_array_equal(np.asarray(obs["ft"]), np.asarray(s.data.sensordata[:, env.ft_ids]))
    with pytest.raises(ValueError, match="cameras"):
        env.render_args(16, ("top",))
    with pytest.raises(ValueError, match="image size"):
        env.render_args(None)  # this env was made without images


def test_bottle_pushed_off_the_shelf_lands_on_the_floor(env, fns, four_layouts):
    """Off the board's robot-side edge the bottle falls to the floor and rests there (a real
    outcome, not a divergence)."""
    y = jax.vmap(layouts.rail_distance)(four_layouts.environment) - 0.06
    lay = four_layouts._replace(bottle_pos=four_layouts.bottle_pos.at[:, 1].set(y))
    s = fns["reset"](_keys(10), lay)
    s = _run(fns, s, [_hold(env, s)] * 60)
    r = np.asarray(layouts.bottle_radius(lay.bottle_type))
    np.testing.assert_allclose(np.asarray(s.data.xpos[:, env.bottle_body_id, 2]), r, atol=0.01)
    assert not np.asarray(s.diverged).any()


def test_cpu_rollouts_step_at_most_cpu_max_worlds():
    """The CPU guard against jaxlib's batched-Cholesky deadlock (sims.CPU_MAX_WORLDS): batches
    above it are split, smaller ones pass unchanged; sims.collect then keeps the same episodes
    (checked by hand: --batch 176 -> 128 wrote the --batch 128 dataset's states exactly)."""
    import jax

    import sims

    assert jax.default_backend() == "cpu"
    assert sims.max_worlds(1024) == sims.CPU_MAX_WORLDS == 128
    assert sims.max_worlds(129) == 128 and sims.max_worlds(64) == 64


def test_in_world_slices_pads_to_one_program_and_equals_one_call(monkeypatch):
    """Above the cap, worlds go through in slices padded to one size: one trace (one compiled
    program) for 7 worlds in slices of 3 (3, 3, 1 padded to 3), results trimmed and equal to the
    uncapped call's; pytrees with the world axis first pass through whole."""
    import jax
    import jax.numpy as jnp

    import sims

    traces = []

    @jax.jit
    def fn(keys, tree):
        traces.append(keys.shape[0])
        noise = jax.vmap(lambda k: jax.random.normal(k, (2,)))(keys)
        return {"a": noise + tree["x"][:, None], "b": (tree["y"] * 2, tree["x"].astype(jnp.int32))}

    keys = jax.random.split(jax.random.PRNGKey(3), 7)
    tree = {"x": jnp.arange(7.0), "y": jnp.arange(14.0).reshape(7, 2)}
    whole = jax.device_get(fn(keys, tree))
    monkeypatch.setattr(sims, "CPU_MAX_WORLDS", 3)
    traces.clear()
    sliced = jax.device_get(sims.in_world_slices(fn, 7, keys, tree))
    assert traces == [3]
    np.testing.assert_array_equal(sliced["a"], whole["a"])
    np.testing.assert_array_equal(sliced["b"][0], whole["b"][0])
    np.testing.assert_array_equal(sliced["b"][1], np.arange(7))
    monkeypatch.setattr(sims, "CPU_MAX_WORLDS", 128)
    assert sims.in_world_slices(fn, 7, keys, tree)["a"].shape == (7, 2)
