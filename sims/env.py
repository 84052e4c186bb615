"""The bottle-recovery env: pure reset / step / observe over a pytree `State`, in MuJoCo MJX.

```python
import sims
env = sims.make("bottle_recovery", image_size=64, cameras=("head_left", "head_right", "wrist"))
layout = env.sample_layout(rng, split="id", environment="A")    # or split="ood"
state = env.reset(rng, layout)
state = env.step(state, action)          # action: (10,) absolute joint targets, GHOST order
obs = env.observe(state)                 # {"state": (10,), "ft": (6,), "images": {cam: (H,W,3)}}
obs = env.observe_as_trained(state, 32)  # images rendered like the dataset's (collect.render_fn)
env.facts                                # ids and dimensions for scoring / kinematics / expert
lay = env.eval_layouts(0, 1000, split="ood", ood="levels")  # independent evaluation layouts
grid = env.eval_grid(split="id", seed=0)  # batched Layout: a paper-style grid (36 X x levels)
lay, dxdz = env.offset_sweep(8)           # ID scenes at carriage offsets up to 20 cm / 8 cm
```

Everything is jit- and vmap-able over `State`/`Layout` alone: the per-world model variations
(environment A/B geometry, bottle size/mass/colour, the support board of the bottle's level) are
gathered from small tables by `world_model(layout)` and swapped into the one MJX model with
`Model.replace` inside `reset`/`step`/`observe`, so callers never vmap a Model.

Control runs at 50 Hz (`control_dt` = 0.02 s); each `step` holds the action as position-actuator
targets for `substeps` physics steps. A world whose physics goes non-finite (or explodes) is
flagged `diverged` and frozen at its last finite state; other worlds in the batch are untouched.
The 0-4 rubric is tracked in `State.score` (see `sims.scoring`).

Two ways to see: `observe` draws the cameras from `state.data`'s geom poses, which MJX computed
at the start of the last physics substep (4 ms before the state's qpos); `observe_as_trained`
renders from `state.data.qpos` through `mjx.kinematics` + `mjx.camlight` exactly as
`sims.collect.render_fn` re-renders dataset frames (one implementation: `render_qpos`), so a
policy sees the images it was trained on.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jaxact.spec import GHOST
from sims import kinematics, layouts, mjcf, scoring, world
from sims.facts import JOINTS, TaskFacts
from sims.layouts import Layout

# The videos' overview view (`render_overview`), in the lift's frame (the lift
# only translates): beside the mast, not behind it, aimed where the fallen bottle lies.
OVERVIEW_POS = (-0.45, -0.35, 0.65)
OVERVIEW_TARGET = (0.0, 0.65, 0.13)
OVERVIEW_FOVY_DEG = 60.0


def _look_at(pos, target) -> np.ndarray:
    """(3, 3) camera axes as columns for a camera at `pos` looking at `target`, horizon level
    (a camera looks along its -z, +y is image up)."""
    f = np.subtract(target, pos, dtype=np.float64)
    f /= np.linalg.norm(f)
    x = np.cross(f, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(x, f), -f], axis=1).astype(np.float32)


_OVERVIEW_MAT = _look_at(OVERVIEW_POS, OVERVIEW_TARGET)

CONTROL_DT = 1.0 / GHOST.fps
# Arm home: the grasp point HOME_TCP (in the lift frame) in front of the lift, just outside the
# shelf and at the working level's height (between its board and the board above), hand pointing
# down with the fingers closing along Y. Solved once by IK from the Panda "ready" pose.
PANDA_READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
HOME_TCP = np.array([0.0, 0.40, layouts.SHOULDER_ABOVE_LIFT - layouts.SHOULDER_ABOVE_BOARD + 0.17])
MAX_SPEED = 50.0  # |qvel| above this (m/s or rad/s) counts as diverged physics


class State(NamedTuple):
    data: mjx.Data
    layout: Layout
    t: jax.Array  # int32: control steps taken
    diverged: jax.Array  # bool: physics went non-finite; the world is frozen
    score: scoring.ScoreState


class BottleRecoveryEnv:
    """The rail robot recovering a fallen bottle on a convenience-store shelf (see module doc)."""

    joint_names = GHOST.joint_names

    def __init__(self, image_size: int | tuple[int, int] | None = 64,
                 cameras: tuple[str, ...] = GHOST.cameras, timeout_s: float | None = None,
                 reset_noise: float = 0.01):
        self.image_size = (image_size, image_size) if isinstance(image_size, int) else image_size
        self.cameras = tuple(cameras)
        variants = [[mujoco.MjModel.from_xml_string(mjcf.build_xml(e, b))
                     for b in range(len(world.BOTTLE_TYPES))] for e in range(len(world.ENVIRONMENTS))]
        self.mj_model = variants[0][world.LARGEST_BOTTLE_TYPE]
        m = self.mj_model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        self.joint_ids = np.array([name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in self.joint_names])
        if (self.joint_ids < 0).any():
            raise ValueError(f"MJCF lacks joints {[j for j, i in zip(self.joint_names, self.joint_ids) if i < 0]}")
        self.qpos_ids = m.jnt_qposadr[self.joint_ids]
        self.dof_ids = m.jnt_dofadr[self.joint_ids]
        self.actuator_ids = np.array([name(mujoco.mjtObj.mjOBJ_ACTUATOR, "act_" + j) for j in self.joint_names])
        assert (m.actuator_trnid[self.actuator_ids, 0] == self.joint_ids).all()
        self.mirror_qpos_id = int(m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, "gripper_mirror")])
        self.bottle_body_id = name(mujoco.mjtObj.mjOBJ_BODY, "bottle")
        bottle_joint = name(mujoco.mjtObj.mjOBJ_JOINT, "bottle_free")
        self.bottle_qpos_id = int(m.jnt_qposadr[bottle_joint])
        self.bottle_dof_id = int(m.jnt_dofadr[bottle_joint])
        self.hand_body_id = name(mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.elbow_body_id = name(mujoco.mjtObj.mjOBJ_BODY, "link4")
        self._lift_body_id = name(mujoco.mjtObj.mjOBJ_BODY, "lift")
        self.tcp_site_id = name(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.geom_ids = {g: name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in (
            "support_board", "upper_board", "pad_left", "pad_right", "bottle_capsule")}
        self.camera_ids = {c: name(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in GHOST.cameras}
        bad = [c for c in self.cameras if c not in self.camera_ids]
        if bad:
            raise ValueError(f"unknown cameras {bad}; expected a subset of {GHOST.cameras}")
        ft = [name(mujoco.mjtObj.mjOBJ_SENSOR, s) for s in ("wrist_force", "wrist_torque")]
        self.ft_ids = np.concatenate([m.sensor_adr[s] + np.arange(3) for s in ft])
        self.ctrl_range = m.actuator_ctrlrange[self.actuator_ids].astype(np.float32)
        self.physics_dt = float(m.opt.timestep)
        self.substeps = int(round(CONTROL_DT / self.physics_dt))
        if abs(self.substeps * self.physics_dt - CONTROL_DT) > 1e-9:
            raise ValueError(f"timestep {self.physics_dt} does not divide the control period {CONTROL_DT}")
        self.control_dt = CONTROL_DT
        self.timeout_s = scoring.TIMEOUT_S if timeout_s is None else float(timeout_s)
        self.episode_length = int(round(self.timeout_s / CONTROL_DT))
        self.settle_steps = int(round(scoring.SETTLE_S / CONTROL_DT))
        self.reset_noise = float(reset_noise)

        # Per-variant tables of the model fields that differ (variant = env * n_types + type).
        flat = [v for row in variants for v in row]
        self._tables = {}
        for field in ("geom_pos", "geom_size", "geom_rgba", "body_mass", "body_inertia",
                      "body_pos", "body_quat"):
            stack = np.stack([getattr(v, field) for v in flat]).astype(np.float32)
            if not np.allclose(stack, stack[:1]):
                self._tables[field] = jnp.asarray(stack)
        # Broad-phase radii must cover every variant's bottle.
        rbound = np.max(np.stack([v.geom_rbound for v in flat]), axis=0)
        self.mj_model.geom_rbound[:] = rbound
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self._bottle_geom_mask = (m.geom_bodyid == self.bottle_body_id)
        # What the rubric, the IK and the expert read (they take this, not the env).
        self.facts = TaskFacts(
            qpos_ids=self.qpos_ids, dof_ids=self.dof_ids, joint_range=m.jnt_range[self.joint_ids],
            tcp_site_id=self.tcp_site_id, hand_body_id=self.hand_body_id,
            elbow_body_id=self.elbow_body_id,
            bottle_body_id=self.bottle_body_id, bottle_dof_id=self.bottle_dof_id,
            pad_geom_ids=(self.geom_ids["pad_left"], self.geom_ids["pad_right"]),
            control_dt=self.control_dt)
        f = self.facts
        self.arm_dof_ids = f.arm_dofs
        self._home = np.asarray(m.qpos0, np.float32).copy()
        self._home[f.rail_qpos] = 0.0
        self._home[f.arm_qpos] = PANDA_READY
        lift0 = np.array([0.0, 0.0, layouts.CARRIAGE_BASE_Z])
        self._home = kinematics.solve_ik_numpy(
            m, self._home, self.tcp_site_id, f.arm_qpos, f.arm_dofs, lift0 + HOME_TCP,
            np.asarray(kinematics.grasp_frame((0, 0, -1), (0, 1, 0)))).astype(np.float32)
        self.home_arm = self._home[f.arm_qpos].copy()
        self._home[f.gripper_qpos] = mjcf.GRIPPER_OPEN
        self._home[self.mirror_qpos_id] = mjcf.GRIPPER_OPEN
        self._scene = None
        self._contact_parts = None

    # ---- layouts -----------------------------------------------------------------------------
    def sample_layout(self, rng: jax.Array, split: str = "id", environment="A") -> Layout:
        return layouts.sample(rng, split, environment)

    def eval_grid(self, split: str = "id", environment="B", seed: int = 0, ood: str = "all") -> Layout:
        return layouts.eval_grid(split, environment, seed, ood)

    def eval_layouts(self, rng_or_seed, n: int, split: str = "id", environment="B",
                     ood: str = "all") -> Layout:
        return layouts.eval_layouts(rng_or_seed, n, split, environment, ood)

    def offset_sweep(self, n_per_cell: int, dx_values=layouts.SWEEP_DX, dz_values=layouts.SWEEP_DZ,
                     environment="B", seed: int = 0) -> tuple[Layout, jax.Array]:
        return layouts.offset_sweep(n_per_cell, dx_values, dz_values, environment, seed)

    # ---- the per-world model -----------------------------------------------------------------
    def world_model(self, layout: Layout) -> mjx.Model:
        """The MJX model of one world: the shared model with this layout's fields swapped in."""
        v = layout.environment * len(world.BOTTLE_TYPES) + layout.bottle_type
        fields = {k: t[v] for k, t in self._tables.items()}
        env = layout.environment
        yc = layouts.rail_distance(env) + world.SHELF_DEPTH / 2
        x = layouts.cabinet_x(env, layout.cabinet)
        z = layouts.board_top(env, layout.level) - world.BOARD_THICKNESS / 2
        gp = fields.get("geom_pos", jnp.asarray(self.mj_model.geom_pos, jnp.float32))
        gp = gp.at[self.geom_ids["support_board"]].set(jnp.stack([x, yc, z]))
        gp = gp.at[self.geom_ids["upper_board"]].set(jnp.stack([x, yc, z + world.LEVEL_PITCH]))
        fields["geom_pos"] = gp
        return self.mjx_model.replace(**fields)

    # ---- reset / step ------------------------------------------------------------------------
    def reset(self, rng: jax.Array, layout: Layout) -> State:
        m = self.world_model(layout)
        qpos = jnp.asarray(self._home)
        qpos = qpos.at[self.facts.rail_qpos].set(layout.rail_start)
        arm_noise = self.reset_noise * jax.random.normal(rng, (len(JOINTS.arm),))
        qpos = qpos.at[self.facts.arm_qpos].add(arm_noise)
        qpos = qpos.at[self.bottle_qpos_id:self.bottle_qpos_id + 3].set(layout.bottle_pos)
        qpos = qpos.at[self.bottle_qpos_id + 3:self.bottle_qpos_id + 7].set(lying_quat(layout.bottle_yaw))
        data = mjx.make_data(m)
        ctrl = jnp.zeros(self.mj_model.nu).at[self.actuator_ids].set(qpos[self.qpos_ids])
        data = data.replace(qpos=qpos, ctrl=ctrl)
        data = mjx.forward(m, data)
        zero = jnp.zeros((), jnp.int32)
        return State(data, layout, zero, jnp.zeros((), bool), scoring.init())

    def step(self, state: State, action: jax.Array) -> State:
        m = self.world_model(state.layout)
        target = jnp.clip(action.astype(jnp.float32), self.ctrl_range[:, 0], self.ctrl_range[:, 1])
        data = state.data.replace(ctrl=state.data.ctrl.at[self.actuator_ids].set(target))
        data = jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(m, d), data)
        bad = ~(jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
                & (jnp.abs(data.qvel) < MAX_SPEED).all())
        diverged = state.diverged | bad
        data = jax.tree_util.tree_map(lambda new, old: jnp.where(diverged, old, new), data, state.data)
        flags = scoring.stage_flags(self.facts, data, state.layout)
        live = ~diverged & (state.t < self.episode_length)
        score = scoring.update(state.score, flags, live, self.settle_steps)
        return State(data, state.layout, state.t + 1, diverged, score)

    # ---- observation -------------------------------------------------------------------------
    def joint_state(self, state: State) -> jax.Array:
        return state.data.qpos[self.qpos_ids]

    @property
    def render_scene(self):
        """The renderer's static scene of this env (built once, on first use)."""
        if self._scene is None:
            from sims import render  # lazy: only envs that render need it

            # Up to 15 boxes overlap one 8x8 tile in this scene (render.tile_load): the default
            # budget of 12 could drop pixels on some layouts.
            self._scene = render.make_scene(self.mj_model, budget={"box": 16})
        return self._scene

    def observe(self, state: State) -> dict[str, Any]:
        obs = {"state": self.joint_state(state), "ft": state.data.sensordata[self.ft_ids]}
        if self.image_size and self.cameras:
            from sims import render

            ids = tuple(int(self.camera_ids[c]) for c in self.cameras)
            imgs = render.render_cameras(self.render_scene, self.world_model(state.layout), state.data,
                                         ids, self.image_size[0], self.image_size[1])
            obs["images"] = {c: imgs[i] for i, c in enumerate(self.cameras)}
        return obs

    def render_args(self, image_size=None, cameras=None) -> tuple[tuple[int, int], tuple[int, ...]]:
        """((H, W), camera ids) for `render_qpos`, defaults filled in; a clear error if bad."""
        size = self.image_size if image_size is None else image_size
        if not size:
            raise ValueError("render_qpos: no image size (the env was made with image_size=None; pass one)")
        h, w = (size, size) if isinstance(size, int) else tuple(size)
        cameras = self.cameras if cameras is None else tuple(cameras)
        bad = [c for c in cameras if c not in self.camera_ids]
        if bad or not cameras:
            raise ValueError(f"render_qpos: cameras {list(cameras)} must be a non-empty subset of "
                             f"{list(GHOST.cameras)}")
        return (int(h), int(w)), tuple(int(self.camera_ids[c]) for c in cameras)

    def render_qpos(self, qpos: jax.Array, layout: Layout, image_size=None, cameras=None) -> jax.Array:
        """(n_cam, H, W, 3) uint8: the cameras of one world at configuration `qpos`, rebuilt by
        `mjx.kinematics` + `mjx.camlight` (camera poses are not part of kinematics) and
        `sims.render`. This is how dataset frames are drawn (`sims.collect.render_fn` calls it),
        so its frames equal the training frames byte for byte. Defaults: the env's image size
        and cameras."""
        from sims import render

        (h, w), ids = self.render_args(image_size, cameras)
        model = self.world_model(layout)
        data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=qpos))
        data = mjx.camlight(model, data)
        return render.render_cameras(self.render_scene, model, data, ids, h, w)

    def render_overview(self, qpos: jax.Array, layout: Layout, size: int = 256) -> jax.Array:
        """(size, size, 3) uint8: a third-person view of one world for evaluation videos, from
        beside and above the lift, looking at the level in front (it follows the carriage on
        both rails). Not a MuJoCo camera of the model, so datasets and policies never see it
        and the model (hence every dataset frame) is unchanged by it."""
        from sims import render

        model = self.world_model(layout)
        data = mjx.kinematics(model, mjx.make_data(model).replace(qpos=qpos))
        pos = data.xpos[self._lift_body_id] + jnp.asarray(OVERVIEW_POS, jnp.float32)
        return render.render_from(self.render_scene, model, data, pos, _OVERVIEW_MAT,
                                  OVERVIEW_FOVY_DEG, int(size), int(size))

    def observe_as_trained(self, state: State, image_size=None, cameras=None) -> dict[str, Any]:
        """`observe` with the images rendered from `state.data.qpos` as the dataset's were
        (`render_qpos`), at `image_size` (default: the env's) for `cameras` (default: the env's):
        {"state": (10,), "ft": (6,), "images": {cam: (H, W, 3) uint8}}. State and F/T are what
        `sims.collect` records (qpos in GHOST order, the raw wrist sensor)."""
        cameras = self.cameras if cameras is None else tuple(cameras)
        imgs = self.render_qpos(state.data.qpos, state.layout, image_size, cameras)
        return {"state": self.joint_state(state), "ft": state.data.sensordata[self.ft_ids],
                "images": {c: imgs[i] for i, c in enumerate(cameras)}}

    @property
    def contact_parts(self):
        """The arm's drawn geoms and the shelf's boxes (`sims.contacts.arm_parts`), built once."""
        if self._contact_parts is None:
            from sims import contacts

            self._contact_parts = contacts.arm_parts(self.mj_model, self._tables.get("geom_size"))
        return self._contact_parts

    def shelf_contacts(self, state: State, tol: float | None = None):
        """Arm links inside the shelf's boards or walls (`sims.contacts.shelf_contacts`)."""
        from sims import contacts

        tol = contacts.PENETRATION_TOL if tol is None else tol
        return contacts.shelf_contacts(self.contact_parts, state.data, state.layout, tol)

    def episode_score(self, state: State) -> jax.Array:
        return scoring.episode_score(state)


def lying_quat(yaw: jax.Array) -> jax.Array:
    """Quaternion (w, x, y, z) of a bottle lying on its side with its neck heading `yaw`."""
    # Rotate the bottle's axis (+z) onto +x (90 deg about +y), then yaw about world z.
    q_tip = jnp.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0], jnp.float32)
    q_yaw = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
    return kinematics.quat_mul(q_yaw, q_tip)


@functools.lru_cache(maxsize=None)
def _cached(image_size, cameras, timeout_s, reset_noise) -> BottleRecoveryEnv:
    return BottleRecoveryEnv(image_size, cameras, timeout_s, reset_noise)


def make(name: str = "bottle_recovery", image_size: int | tuple[int, int] | None = 64,
         cameras: tuple[str, ...] = GHOST.cameras, timeout_s: float | None = None,
         reset_noise: float = 0.01) -> BottleRecoveryEnv:
    """Build (or reuse) an env. `image_size=None` or `cameras=()` gives observations without
    images. Envs are cached per argument set so jitted functions can share one instance."""
    if name != "bottle_recovery":
        raise ValueError(f"unknown env {name!r}; available: ['bottle_recovery']")
    if isinstance(image_size, list):
        image_size = tuple(image_size)
    return _cached(image_size, tuple(cameras), timeout_s, reset_noise)
