"""Arm-link penetrations of the shelf (sims.contacts), against MuJoCo C's own geometry
(`mj_geomDistance`) and hand-made poses whose outcome the MJCF's numbers predict.

The expert's rollout reuses the layouts, keys and shapes of tests/test_collect.py's first batch,
so with the persistent compile cache the two files share one compiled rollout.
"""

import mujoco
import numpy as np
import pytest

import sims  # noqa: F401  (sets XLA flags before jax)
import jax
import jax.numpy as jnp
from mujoco import mjx

from sims import collect, contacts, kinematics, layouts, mjcf, world

N_POSES = 24  # every hand-made batch is padded to this size (one compilation)
TOL = contacts.PENETRATION_TOL


@pytest.fixture(scope="session")
def env():
    return sims.make("bottle_recovery", image_size=None)


@pytest.fixture(scope="session")
def at_qpos(env):
    """qpos, layout -> (ShelfContacts, depths) of one world, vmapped and jitted."""
    def one(qpos, layout):
        model = env.world_model(layout)
        data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=qpos))
        parts = env.contact_parts
        return contacts.shelf_contacts(parts, data, layout), contacts.depths(parts, data)

    return jax.jit(jax.vmap(one))


@pytest.fixture(scope="session")
def expert_run(env):
    bot = collect.expert_for(env)
    steps = bot.max_steps + collect.TAIL_STEPS
    lay = collect.sample_layouts(5, 0, 4, ("A", "B"))
    traj = jax.device_get(collect.run_episodes(env, bot, collect.episode_keys_for(5, 0, 4), lay, steps))
    ok = (np.asarray(traj.final_stage) == 4) & ~np.asarray(traj.diverged)
    lengths = np.argmax(np.asarray(traj.done), axis=1) + 1 + collect.TAIL_STEPS
    return traj, lay, np.flatnonzero(ok), lengths


def _mujoco_depths(env, layout, qpos):
    """(len(qpos), n_arm_geoms, n_shelf) -mj_geomDistance of every arm geom and shelf geom of
    the layout's cabinet (others: nan), from MuJoCo C's compiled variant of that world."""
    p = env.contact_parts
    m = mujoco.MjModel.from_xml_string(mjcf.build_xml(int(layout.environment), int(layout.bottle_type)))
    d = mujoco.MjData(m)
    arm = np.zeros(len(p.geom_body), np.int64)
    for geoms, rows in ((p.capsule_geoms, p.capsule_rows), (p.box_geoms, p.box_rows),
                        (p.cylinder_geoms, p.cylinder_rows)):
        arm[rows] = geoms
    near = np.flatnonzero(p.shelf_cabinet == int(layout.cabinet))
    out = np.full((len(qpos), len(arm), len(p.shelf_geoms)), np.nan)
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for r, g in enumerate(arm):
            for s in near:
                out[i, r, s] = -mujoco.mj_geomDistance(m, d, int(g), int(p.shelf_geoms[s]), 0.5, None)
    return out


def _check_against_mujoco(ours, ref, arm_rows_exact):
    """Overlap flags agree everywhere; depths agree where MuJoCo reports a shallow overlap
    (< 1 cm: for a capsule piercing a board MuJoCo's depth is less than the translation that
    separates them, which is ours), and we never report more clearance than there is (box and
    cylinder distances are separating-axis lower bounds); capsule distances are exact."""
    valid = ~np.isnan(ref)
    assert ((ours > TOL) == (ref > TOL))[valid].all()
    shallow = valid & (ref > 0) & (ref < 0.01)
    np.testing.assert_allclose(ours[shallow], ref[shallow], atol=3e-4)
    apart = valid & (ref < 0) & (ref > -0.4)  # (mj_geomDistance stops at distmax 0.5)
    assert (ours[apart] >= ref[apart] - 1e-5).all()
    # Capsules and spheres: the exact distance to the boxes near them (farther boxes are only
    # bounded: contacts.CANDIDATES).
    exact = apart & (ref > -0.05) & arm_rows_exact[None, :, None]
    assert exact.any()
    np.testing.assert_allclose(ours[exact], ref[exact], atol=1e-4)


def _rows_exact(env):
    p = env.contact_parts
    exact = np.zeros(len(p.geom_body), bool)
    exact[p.capsule_rows] = True
    return exact


def _tile(layout, n):
    """An unbatched layout repeated n times."""
    return jax.tree_util.tree_map(lambda x: jnp.repeat(jnp.asarray(x)[None], n, 0), layout)


def _pad(q):
    return np.concatenate([q, np.repeat(q[-1:], N_POSES - len(q), 0)])


@pytest.fixture(scope="session")
def hand_made(env):
    """Poses of one ID world (environment B, cabinet 1, level 2) by MuJoCo C IK, the hand
    pointing down with the fingers closing along Y and the grasp point 4 cm inside the shelf's
    robot-side edge at `h` above the board; plus what the MJCF's numbers predict."""
    m = env.mj_model
    lay = layouts.make_layout(1, 1, 2, 0, 0.0, 0.0)
    q0 = np.asarray(env._home, np.float64).copy()
    q0[env.qpos_ids[:2]] = np.asarray(lay.rail_start)
    top = float(layouts.board_top(1, 2))
    y = float(layouts.rail_distance(1)) + 0.04
    x_c = float(layouts.cabinet_x(1, 1))
    down = np.asarray(kinematics.grasp_frame((0, 0, -1), (0, 1, 0)))
    d = mujoco.MjData(m)

    def ik(x, h):  # the carriage square in front of the target (no lateral reach)
        target = np.array([x, y, top + h])
        start = q0.copy()
        start[env.qpos_ids[0]] = x
        q = kinematics.solve_ik_numpy(m, start, env.tcp_site_id, env.qpos_ids[2:9], env.arm_dof_ids,
                                      target, down)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        assert np.abs(d.site_xpos[env.tcp_site_id] - target).max() < 1e-3, (x, h)
        return q

    hand_box = max((g for g in range(m.ngeom) if m.geom_bodyid[g] == env.hand_body_id
                    and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX), key=lambda g: m.geom_size[g].prod())
    # Hand pointing down: the hand box's top is TCP_Z - its offset towards the fingers + its
    # half height above the grasp point; the wrist (link7's cylinder) is centred on it.
    box_top = mjcf.TCP_Z - m.geom_pos[hand_box][2] + m.geom_size[hand_box][2]
    wrist = [g for g in range(m.ngeom) if m.body(int(m.geom_bodyid[g])).name == "link7"
             and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER][0]
    wall_inner = x_c + world.CABINET_WIDTH / 2 - world.WALL_THICKNESS / 2  # the right wall
    poses = {
        "home": q0,
        "in the shelf, clear": ik(x_c, 0.03),
        "hand into the upper board": ik(x_c, 0.26),
        # Closed to 2 x 1 cm, so both fingers are over the board, not in front of its edge.
        "fingers into the support board": _with_gripper(env, ik(x_c, 0.01), 0.01),
        "wrist into the side wall": ik(wall_inner - m.geom_size[wrist][0] + 0.01, 0.03),
    }
    upper_depth = 0.26 + box_top - (world.LEVEL_PITCH - world.BOARD_THICKNESS)
    return lay, poses, float(upper_depth)


def _with_gripper(env, q, opening):
    q = q.copy()
    q[env.qpos_ids[9]] = q[env.mirror_qpos_id] = opening
    return q


def test_hand_made_poses_penetrate_where_the_geometry_says(env, at_qpos, hand_made):
    lay, poses, upper_depth = hand_made
    names = list(poses)
    q = np.stack([poses[n] for n in names])
    c, d = at_qpos(jnp.asarray(_pad(q)), _tile(lay, N_POSES))
    c = jax.tree_util.tree_map(lambda x: np.asarray(x)[:len(names)], c)
    bodies = env.contact_parts.body_names
    hits = {n: {bodies[j] for j in np.flatnonzero(c.bodies[i])} for i, n in enumerate(names)}
    # (support board, upper board, other) flags
    where = {n: (bool(c.support_board[i]), bool(c.upper_board[i]), bool(c.other[i])) for i, n in enumerate(names)}
    depth = dict(zip(names, c.max_depth))
    assert hits["home"] == set() and depth["home"] < -0.03  # the hand is outside the shelf
    assert hits["in the shelf, clear"] == set()
    assert -0.015 < depth["in the shelf, clear"] < 0  # the fingers ~8 mm above the board
    assert hits["hand into the upper board"] == {"hand"}
    assert where["hand into the upper board"] == (False, True, False)
    assert depth["hand into the upper board"] == pytest.approx(upper_depth, abs=1e-3)  # 3.3 cm
    assert hits["fingers into the support board"] == {"finger_left", "finger_right"}
    assert where["fingers into the support board"] == (True, False, False)
    assert "link7" in hits["wrist into the side wall"]
    assert where["wrist into the side wall"] == (False, False, True)
    assert depth["wrist into the side wall"] >= 0.01 - 1e-3
    assert (c.count == np.asarray([len(hits[n]) for n in names])).all()
    _check_against_mujoco(np.asarray(d)[:len(names)], _mujoco_depths(env, jax.device_get(lay), q),
                          _rows_exact(env))


def test_expert_frames_agree_with_mujoco(env, at_qpos, expert_run):
    traj, lay, ok, lengths = expert_run
    assert len(ok) >= 1
    i = int(ok[0])
    t = np.linspace(0, lengths[i] - 1, N_POSES).astype(int)
    q = np.asarray(traj.qpos[i])[t]
    lay_i = jax.tree_util.tree_map(lambda x: np.asarray(x)[i], lay)
    _, d = at_qpos(jnp.asarray(q), _tile(lay_i, N_POSES))
    _check_against_mujoco(np.asarray(d), _mujoco_depths(env, lay_i, q), _rows_exact(env))


def test_successful_expert_episodes_keep_the_arm_out_of_the_shelf(env, at_qpos, expert_run):
    """The links are visual only in the physics, so nothing but the expert's plan keeps them out
    of the boards and walls (sims.expert: the hand comes in and leaves tilted, the elbow swung
    aside and low, the turn kept between the two boards)."""
    traj, lay, ok, lengths = expert_run
    n, steps = traj.qpos.shape[:2]
    c, _ = at_qpos(jnp.asarray(traj.qpos.reshape(n * steps, -1)),
                   jax.tree_util.tree_map(lambda x: jnp.repeat(x, steps, 0), lay))
    count = np.asarray(c.count).reshape(n, steps)
    for i in ok:
        assert count[i, :lengths[i]].max() == 0, (i, np.flatnonzero(count[i, :lengths[i]]))
