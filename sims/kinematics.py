"""Arm kinematics on MJX: the grasp point's pose and damped-least-squares IK (jit/vmap-able).

The scripted expert and the tests use these to turn Cartesian grasp-point targets into joint
targets. Only MJX kinematics run (no collision, no dynamics), so an IK solve is cheap; the rail
joints stay where they are unless `use_rails=True` (the paper's episodes barely move X).

```python
from sims import kinematics as kin
pos, mat = kin.tcp_pose(env.facts, model, qpos)
q = kin.solve_ik(env.facts, model, qpos, target_pos, target_mat)   # full qpos, new arm joints
R = kin.grasp_frame(down=(0, 0, -1), fingers=(0, 1, 0))         # hand orientation helper
q = kin.solve_ik(env.facts, model, qpos, pos, R, elbow=(target, weight))  # + elbow posture
```
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims.facts import JOINTS, TaskFacts


def _kinematics(model: mjx.Model, qpos: jax.Array) -> mjx.Data:
    data = mjx.make_data(model).replace(qpos=qpos)
    return mjx.com_pos(model, mjx.kinematics(model, data))


def tcp_frame(facts: TaskFacts, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """World position (3,) and rotation matrix (3, 3) of the grasp point in `data` (whose site
    poses are computed: kinematics, forward or a step)."""
    return data.site_xpos[facts.tcp_site_id], data.site_xmat[facts.tcp_site_id]


def tcp_pose(facts: TaskFacts, model: mjx.Model, qpos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World position (3,) and rotation matrix (3, 3) of the grasp point between the pads."""
    return tcp_frame(facts, mjx.kinematics(model, mjx.make_data(model).replace(qpos=qpos)))


def grasp_frame(approach, fingers) -> jax.Array:
    """Hand rotation whose z (approach direction) is `approach` and whose y (the fingers' closing
    axis) is `fingers` made orthogonal to it. Columns are the hand's axes in world frame."""
    z = jnp.asarray(approach, jnp.float32)
    z = z / jnp.linalg.norm(z)
    y = jnp.asarray(fingers, jnp.float32)
    y = y - (y @ z) * z
    y = y / jnp.linalg.norm(y)
    return jnp.stack([jnp.cross(y, z), y, z], axis=1)


def rotation_error(mat: jax.Array, target: jax.Array) -> jax.Array:
    """Axis-angle-like error (3,) that rotates `mat` towards `target` (small-angle exact)."""
    return 0.5 * (jnp.cross(mat[:, 0], target[:, 0]) + jnp.cross(mat[:, 1], target[:, 1])
                  + jnp.cross(mat[:, 2], target[:, 2]))


def solve_ik(facts: TaskFacts, model: mjx.Model, qpos: jax.Array, target_pos: jax.Array,
             target_mat: jax.Array | None = None, iters: int = 40, damping: float = 0.05,
             rot_weight: float = 0.3, max_step: float = 0.2, use_rails: bool = False,
             elbow: tuple[jax.Array, jax.Array] | None = None, null_step: float = 0.01,
             limit_gain: float = 0.1) -> jax.Array:
    """Damped least squares on the MJX Jacobian of the grasp point.

    Returns the full qpos with the arm joints (and the rails if `use_rails`) moved so the grasp
    point reaches `target_pos` (and orientation `target_mat`, if given). Joint limits are
    respected by clipping after every iteration; `max_step` bounds each iteration's joint change
    (rad or m) so far targets are approached along a well-conditioned path.

    `elbow` = (target (3,), weight (3,)): a secondary task in the arm's null space (its one
    redundant degree of freedom, the elbow's swivel about the shoulder-wrist line) pulls the
    elbow (`facts.elbow_body_id`'s origin) towards `target`, per axis by `weight` (0: free);
    at most `null_step` rad per iteration, so the posture drifts over control steps while the
    grasp point tracks its target; with it, `limit_gain` pushes the joints away from their
    limits (cubic in the distance from mid-range).
    """
    joints = list(JOINTS.rails_and_arm if use_rails else JOINTS.arm)
    dofs, qids = facts.dof_ids[joints], facts.qpos_ids[joints]
    lo, hi = jnp.asarray(facts.joint_range[joints, 0]), jnp.asarray(facts.joint_range[joints, 1])
    body = facts.hand_body_id

    def body_fn(_, q):
        d = _kinematics(model, q)
        pos, mat = tcp_frame(facts, d)
        jacp, jacr = mjx.jac(model, d, pos, body)
        err = target_pos - pos
        jac = jacp[dofs].T
        if target_mat is not None:
            err = jnp.concatenate([err, rot_weight * rotation_error(mat, target_mat)])
            jac = jnp.concatenate([jac, rot_weight * jacr[dofs].T], axis=0)
        jjt = jac @ jac.T + damping**2 * jnp.eye(jac.shape[0])
        dq = jac.T @ jnp.linalg.solve(jjt, err)
        dq = dq * jnp.minimum(1.0, max_step / (jnp.max(jnp.abs(dq)) + 1e-9))
        if elbow is not None:
            e_target, e_weight = elbow
            e_pos = d.xpos[facts.elbow_body_id]
            e_jac = mjx.jac(model, d, e_pos, facts.elbow_body_id)[0][dofs].T
            grad = e_jac.T @ (e_weight * (e_target - e_pos))
            # Away from the joint limits (weak in mid-range): a clipped joint stalls the grasp
            # point, and the swivel can carry the wrist joints towards their limits.
            mid, half = (hi + lo) / 2, (hi - lo) / 2
            grad = grad - limit_gain * ((q[qids] - mid) / half) ** 3
            null = grad - jac.T @ jnp.linalg.solve(jjt, jac @ grad)
            dq = dq + null * jnp.minimum(1.0, null_step / (jnp.max(jnp.abs(null)) + 1e-9))
        return q.at[qids].set(jnp.clip(q[qids] + dq, lo, hi))

    return jax.lax.fori_loop(0, iters, body_fn, qpos)


def solve_ik_numpy(mj_model, qpos, site_id: int, qpos_ids, dof_ids, target_pos, target_mat,
                   iters: int = 200, damping: float = 0.05, rot_weight: float = 0.3):
    """The same damped least squares with MuJoCo C (host side, for constants such as the home
    pose, computed once without compiling anything)."""
    import mujoco
    import numpy as np

    data = mujoco.MjData(mj_model)
    q = np.array(qpos, np.float64)
    jnt = mj_model.dof_jntid[np.asarray(dof_ids)]
    lo, hi = mj_model.jnt_range[jnt, 0], mj_model.jnt_range[jnt, 1]
    jacp, jacr = np.zeros((3, mj_model.nv)), np.zeros((3, mj_model.nv))
    for _ in range(iters):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj_model, data)
        mujoco.mj_comPos(mj_model, data)
        pos, mat = data.site_xpos[site_id], data.site_xmat[site_id].reshape(3, 3)
        mujoco.mj_jacSite(mj_model, data, jacp, jacr, site_id)
        err = np.concatenate([target_pos - pos, rot_weight * np.asarray(rotation_error(mat, target_mat))])
        jac = np.concatenate([jacp[:, dof_ids], rot_weight * jacr[:, dof_ids]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
        dq *= min(1.0, 0.2 / (np.abs(dq).max() + 1e-12))
        q[qpos_ids] = np.clip(q[qpos_ids] + dq, lo, hi)
    return q


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (w, x, y, z) quaternions: the rotation b, then a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
