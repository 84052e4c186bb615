"""MJCF of the rail robot and the shelf world, generated from `sims.world`.

`build_xml(environment, bottle_type)` returns the whole scene as one MJCF string. Every variant
(environment A/B x bottle type) has the same bodies, joints and geoms in the same order; only
positions, sizes, colours and masses differ, so `sims.env` compiles all variants once and swaps
those few fields into the MJX model per world. `sims/assets/bottle_recovery.xml` is the
environment-A / largest-bottle variant written out for inspection (a test keeps it in sync).

Robot: an X carriage (slide `rail_x`) on a floor rail, a lift (slide `rail_z`) on its mast, a
Franka-Panda-like 7-DoF arm (link lengths, joint limits, gains and force limits from the Panda)
mounted facing the shelves, and a parallel gripper (`gripper`, with `gripper_mirror` coupled by
an equality). Position actuators on the 10 controlled joints, in `jaxact.spec.GHOST` order.
Wrist force/torque sensor at `ft_site`; cameras `head_left`/`head_right` (stereo, on the lift)
and `wrist` (on the hand).

Contacts are all explicit `<pair>`s (every geom has contype=conaffinity=0): the fallen bottle's
capsule and foot spheres against the support board of its level, the bottle against the two box
finger pads, the fingertips and the hand against the support board, and the hand against the
board above, and the bottle against the floor (a bottle knocked off the shelf lands there
instead of falling forever). Collision proxies are in group 3 (not rendered); what the camera sees are
visual-only geoms in groups 0-2 (bottles are drawn as cylinders).
"""

from __future__ import annotations

import math

from jaxact.spec import GHOST
from sims import world
from sims.facts import JOINTS

ARM_BASE_Y = 0.12  # arm base on the lift, towards the shelves
# The stereo head sits beside the arm (to its right, seen from the robot) at the working level's
# height: from there both cameras see the fallen bottle past the arm in every ID layout (checked
# with mj_ray from candidate mounts; above the arm the forearm and hand hide the bottle).
HEAD_CAMERA_X = 0.20
HEAD_CAMERA_HEIGHT = 0.25  # above the arm base
HEAD_CAMERA_TILT_DEG = 12.0
HEAD_BASELINE = 0.12
FINGER_Z = 0.0584  # finger bodies below the hand origin (Panda)
PAD_HALF = (0.015, 0.006, 0.022)  # finger pad box half-sizes (x, thickness y, length z)
PAD_Z = 0.030  # pad centre below the finger origin
TCP_Z = FINGER_Z + PAD_Z  # grasp centre (between the pads) in the hand frame
GRIPPER_OPEN = GHOST.joint_limits[JOINTS.gripper][1]  # finger travel: pad gap = 2 x joint value
# Gripper position gain (N/m): closed ~25 mm past the bottle's surface the fingers squeeze with
# up to the 60 N force limit (Panda: 70 N continuous), enough to hold the bottle's weight while
# it is turned in the grasp.
GRIPPER_KP = 2400
FOOT_RADIUS = 0.004

# Panda joint limits (rad), actuator gains and force limits (franka_emika_panda, MuJoCo Menagerie)
# The robot's facts live in jaxact.spec; sims.facts.JOINTS says which joints are the arm's.
ARM_RANGE = tuple(GHOST.joint_limits[i] for i in JOINTS.arm)
ARM_KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
ARM_KV = (450, 450, 350, 350, 200, 200, 200)
ARM_FORCE = (87, 87, 87, 87, 12, 12, 12)
ARM_MASS = (3.06, 2.34, 2.36, 2.38, 2.43, 3.50, 1.47, 0.45)  # link1..link7, hand
RAIL_X_RANGE, RAIL_Z_RANGE = (GHOST.joint_limits[i] for i in JOINTS.rails)


def _f(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def bottle_geometry(bt: world.BottleType) -> dict:
    """Visual and collision geometry of a bottle in its body frame (z = axis, neck at +z)."""
    r, h = bt.radius, bt.height
    bottom = -h / 2
    body_top = bottom + 0.78 * h
    capsule_lo, capsule_hi = bottom + FOOT_RADIUS, bottom + 0.82 * h
    foot_ring = r - FOOT_RADIUS - 0.002
    return {
        "body": (r, 0.39 * h, bottom + 0.39 * h),  # cylinder radius, half height, centre z
        "neck": (0.45 * r, 0.085 * h, body_top + 0.085 * h),
        "cap": (0.48 * r, 0.025 * h, h / 2 - 0.025 * h),
        "capsule": (r, (capsule_hi - capsule_lo) / 2 - r, (capsule_hi + capsule_lo) / 2),
        "feet": [(foot_ring * math.cos(a), foot_ring * math.sin(a), bottom + FOOT_RADIUS)
                 for a in (0.0, math.pi / 2, math.pi, 1.5 * math.pi)],
        "inertia": (bt.mass * (3 * r * r + h * h) / 12,) * 2 + (bt.mass * r * r / 2,),
    }


def _shelf_xml(env: world.Environment, ie: int) -> str:
    out = []
    half_w = world.CABINET_WIDTH / 2
    y_front = env.rail_distance
    yc = y_front + world.SHELF_DEPTH / 2
    n_board = world.N_LEVELS + 1  # the top board closes the cabinet
    height = world.board_top(ie, world.N_LEVELS) + world.BOARD_THICKNESS
    for c in range(world.N_CABINETS):
        xc = float(world.cabinet_x(ie, c))
        wood = "0.62 0.60 0.58 1" if c != world.OOD_CABINET else "0.50 0.56 0.62 1"
        for k in range(n_board):
            zt = float(world.board_top(ie, k))
            out.append(
                f'<geom name="board_{c}_{k}" type="box" size="{_f(half_w, world.SHELF_DEPTH / 2, world.BOARD_THICKNESS / 2)}" '
                f'pos="{_f(xc, yc, zt - world.BOARD_THICKNESS / 2)}" rgba="{wood}" group="0"/>'
            )
        for side, dx in (("l", -half_w), ("r", half_w)):
            out.append(
                f'<geom name="wall_{c}_{side}" type="box" size="{_f(world.WALL_THICKNESS / 2, world.SHELF_DEPTH / 2, height / 2)}" '
                f'pos="{_f(xc + dx, yc, height / 2)}" rgba="0.45 0.45 0.48 1" group="0"/>'
            )
        lanes = [xc - world.LANE_HALF_SPAN + 2 * world.LANE_HALF_SPAN * i / (world.LANES - 1)
                 for i in range(world.LANES)]
        for k in range(world.N_LEVELS):
            zt = float(world.board_top(ie, k))
            for j, lane in enumerate(env.standing_lanes[k]):
                bt = world.BOTTLE_TYPES[world.ID_BOTTLE_TYPES[(c + k + j) % len(world.ID_BOTTLE_TYPES)]]
                out.append(
                    f'<geom name="standing_{c}_{k}_{j}" type="cylinder" size="{_f(bt.radius, bt.height / 2)}" '
                    f'pos="{_f(lanes[lane], y_front + world.LANE_DEPTH, zt + bt.height / 2)}" '
                    f'rgba="{_f(*bt.rgba)}" group="1"/>'
                )
    # Collision-only boards of the fallen bottle's level and the level above, moved per world.
    slab = _f(half_w - world.WALL_THICKNESS / 2, world.SHELF_DEPTH / 2, world.BOARD_THICKNESS / 2)
    for name, k in (("support_board", 1), ("upper_board", 2)):
        z = float(world.board_top(ie, k)) - world.BOARD_THICKNESS / 2
        out.append(f'<geom name="{name}" type="box" size="{slab}" pos="{_f(float(world.cabinet_x(ie, 0)), yc, z)}" '
                   f'group="3" friction="0.6 0.005 0.0001"/>')
    return "\n    ".join(out)


def _bottle_xml(bt: world.BottleType) -> str:
    g = bottle_geometry(bt)
    body, neck, cap, cap_rgba = g["body"], g["neck"], g["cap"], _f(*bt.cap_rgba)
    rgba = _f(*bt.rgba)
    feet = "\n      ".join(
        f'<geom name="bottle_foot{i}" type="sphere" size="{FOOT_RADIUS}" pos="{_f(*p)}" group="3"/>'
        for i, p in enumerate(g["feet"])
    )
    return f"""<body name="bottle" pos="{_f(float(world.cabinet_x(0, 0)), 0.61, 0.62)}" quat="0.7071068 0 0.7071068 0">
      <freejoint name="bottle_free"/>
      <inertial pos="0 0 0" mass="{bt.mass:.6g}" diaginertia="{_f(*g['inertia'])}"/>
      <geom name="bottle_capsule" type="capsule" size="{_f(g['capsule'][0], g['capsule'][1])}" pos="0 0 {g['capsule'][2]:.6g}" group="3"/>
      {feet}
      <geom name="bottle_body_vis" type="cylinder" size="{_f(body[0], body[1])}" pos="0 0 {body[2]:.6g}" rgba="{rgba}" group="1"/>
      <geom name="bottle_neck_vis" type="cylinder" size="{_f(neck[0], neck[1])}" pos="0 0 {neck[2]:.6g}" rgba="{rgba}" group="1"/>
      <geom name="bottle_cap_vis" type="cylinder" size="{_f(cap[0], cap[1])}" pos="0 0 {cap[2]:.6g}" rgba="{cap_rgba}" group="1"/>
    </body>"""


def _arm_xml() -> str:
    r = ARM_RANGE
    m = ARM_MASS
    white, grey = 'rgba="0.92 0.92 0.92 1"', 'rgba="0.25 0.25 0.28 1"'

    def inertial(i: int, pos: str) -> str:
        return f'<inertial pos="{pos}" mass="{m[i]}" diaginertia="0.02 0.02 0.01"/>'

    ts, tc = math.sin(math.radians(20)), math.cos(math.radians(20))
    return f"""<body name="link0" pos="0 {ARM_BASE_Y} 0" quat="0.7071068 0 0 0.7071068" gravcomp="1">
          <inertial pos="0 0 0.1" mass="3.5" diaginertia="0.02 0.02 0.01"/>
          <geom type="cylinder" size="0.07 0.03" pos="0 0 0.03" {grey} group="0"/>
          <geom type="capsule" fromto="0 0 0.06 0 0 0.26" size="0.06" {white} group="0"/>
          <body name="link1" pos="0 0 0.333" gravcomp="1">
            {inertial(0, "0 -0.03 -0.07")}
            <joint name="arm_1" range="{_f(*r[0])}"/>
            <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06" {white} group="0"/>
            <body name="link2" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
              {inertial(1, "0 -0.07 0.03")}
              <joint name="arm_2" range="{_f(*r[1])}"/>
              <geom type="capsule" fromto="0 0 0 0 -0.25 0" size="0.055" {white} group="0"/>
              <body name="link3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                {inertial(2, "0.04 0.02 -0.07")}
                <joint name="arm_3" range="{_f(*r[2])}"/>
                <geom type="capsule" fromto="0 0 -0.08 0.0825 0 0" size="0.05" {white} group="0"/>
                <body name="link4" pos="0.0825 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                  {inertial(3, "-0.05 0.1 0.03")}
                  <joint name="arm_4" range="{_f(*r[3])}"/>
                  <geom type="capsule" fromto="0 0 0 -0.0825 0.05 0" size="0.05" {grey} group="0"/>
                  <geom type="capsule" fromto="-0.0825 0.05 0 -0.0825 0.30 0" size="0.045" {white} group="0"/>
                  <body name="link5" pos="-0.0825 0.384 0" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
                    {inertial(4, "0 0.04 -0.1")}
                    <joint name="arm_5" range="{_f(*r[4])}"/>
                    <geom type="capsule" fromto="0 0 -0.06 0 0 0.02" size="0.045" {white} group="0"/>
                    <body name="link6" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                      {inertial(5, "0.06 0.01 0")}
                      <joint name="arm_6" range="{_f(*r[5])}"/>
                      <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" {grey} group="0"/>
                      <body name="link7" pos="0.088 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                        {inertial(6, "0 0 0.08")}
                        <joint name="arm_7" range="{_f(*r[6])}"/>
                        <geom type="cylinder" fromto="0 0 0 0 0 0.08" size="0.04" {white} group="0"/>
                        <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                          <inertial pos="0 0 0.03" mass="{m[7]}" diaginertia="0.003 0.002 0.002"/>
                          <site name="ft_site" pos="0 0 0" size="0.01" group="4"/>
                          <site name="tcp" pos="0 0 {TCP_Z:.6g}" size="0.008" group="4"/>
                          <geom type="box" size="0.02 0.095 0.025" pos="0 0 0.03" {white} group="0"/>
                          <geom name="hand_collision" type="capsule" fromto="0 -0.085 0.03 0 0.085 0.03" size="0.028" group="3"/>
                          <camera name="wrist" pos="0.065 0 0.02" xyaxes="0 1 0 {tc:.6f} 0 {ts:.6f}" fovy="75"/>
                          <geom type="box" size="0.012 0.02 0.012" pos="0.065 0 -0.006" {grey} group="0"/>
                          {_finger_xml("gripper", 1)}
                          {_finger_xml("gripper_mirror", -1)}
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>"""


def _finger_xml(joint: str, side: int) -> str:
    px, pt, pl = PAD_HALF
    y = side * pt
    name = "left" if side > 0 else "right"
    return f"""<body name="finger_{name}" pos="0 0 {FINGER_Z}" gravcomp="1">
                            <inertial pos="0 {y:.6g} 0.03" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>
                            <joint name="{joint}" type="slide" axis="0 {side} 0" range="0 {GRIPPER_OPEN}" armature="0.01" damping="2"/>
                            <geom type="box" size="{_f(px, pt, pl + 0.004)}" pos="{_f(0, y, PAD_Z - 0.004)}" rgba="0.25 0.25 0.28 1" group="0"/>
                            <geom name="pad_{name}" type="box" size="{_f(px, pt, pl)}" pos="{_f(0, y, PAD_Z)}" group="3"/>
                            <geom name="tip_{name}" type="sphere" size="0.006" pos="{_f(0, y, PAD_Z + pl + 0.002)}" group="3"/>
                          </body>"""


def build_xml(environment: int = 0, bottle_type: int | None = None) -> str:
    """The full scene MJCF for one (environment, bottle type) variant."""
    if not 0 <= environment < len(world.ENVIRONMENTS):
        raise ValueError(f"build_xml: environment index {environment} not in [0, {len(world.ENVIRONMENTS)})")
    if bottle_type is None:
        bottle_type = world.LARGEST_BOTTLE_TYPE
    if not 0 <= bottle_type < len(world.BOTTLE_TYPES):
        raise ValueError(f"build_xml: bottle type {bottle_type} not in [0, {len(world.BOTTLE_TYPES)})")
    env = world.ENVIRONMENTS[environment]
    bt = world.BOTTLE_TYPES[bottle_type]
    th = math.radians(HEAD_CAMERA_TILT_DEG)
    cams = "\n        ".join(
        f'<camera name="head_{side}" pos="{_f(HEAD_CAMERA_X + dx, -0.02, HEAD_CAMERA_HEIGHT)}" '
        f'xyaxes="1 0 0 0 {math.sin(th):.6f} {math.cos(th):.6f}" fovy="62"/>'
        for side, dx in (("left", -HEAD_BASELINE / 2), ("right", HEAD_BASELINE / 2))
    )
    arm_acts = "\n    ".join(
        f'<position name="act_arm_{i + 1}" joint="arm_{i + 1}" kp="{ARM_KP[i]}" kv="{ARM_KV[i]}" '
        f'forcerange="{-ARM_FORCE[i]} {ARM_FORCE[i]}" ctrlrange="{_f(*ARM_RANGE[i])}"/>'
        for i in range(7)
    )
    # Finger pads: a stiff, high-impedance contact (solimp 0.99) with fast friction dynamics
    # (solreffriction). With MuJoCo's defaults (impedance 0.9-0.95, timeconst 0.02) a
    # "sticking" soft friction constraint still lets the bottle creep 10-15 mm along the pads
    # while it is turned in the grasp, far below the Coulomb limit (|f_t| < 0.5 mu f_n
    # measured): the creep speed scales with (1 - imp) / imp and the time constant.
    pad_pair = ('condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solimp="0.99 0.99 0.001" '
                'solreffriction="0.008 1"')
    board_pair = 'condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"'
    feet_pairs = "\n    ".join(
        f'<pair geom1="bottle_foot{i}" geom2="support_board" {board_pair}/>' for i in range(4)
    )
    rail_len = RAIL_X_RANGE[1] - RAIL_X_RANGE[0] + 0.6
    return f"""<mujoco model="bottle_recovery_{env.name}_{bt.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" solver="Newton" iterations="10" ls_iterations="10"
          cone="elliptic" impratio="10"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <asset><material name="default_material" rgba="0.8 0.8 0.8 1"/></asset>
  <default>
    <geom contype="0" conaffinity="0" friction="0.8 0.005 0.0001"/>
    <joint damping="1" armature="0.1"/>
  </default>
  <worldbody>
    <light name="sun" pos="1.5 -1.5 3.5" dir="0 0.6 -0.8" directional="true"/>
    <geom name="floor" type="box" size="{_f(rail_len / 2 + 1.0, 1.5, 0.01)}" pos="{_f(1.8, 0.4, -0.01)}" rgba="0.35 0.36 0.38 1" group="0"/>
    <geom name="floor_collision" type="plane" size="0 0 1" pos="0 0 0" group="3"/>
    <geom name="rail" type="box" size="{_f(rail_len / 2, 0.05, 0.02)}" pos="{_f(1.8, 0.0, 0.02)}" rgba="0.2 0.2 0.22 1" group="0"/>
    {_shelf_xml(env, environment)}
    <body name="carriage" pos="0 0 0.04">
      <inertial pos="0 0 0.1" mass="25" diaginertia="2 2 2"/>
      <joint name="rail_x" type="slide" axis="1 0 0" range="{_f(*RAIL_X_RANGE)}" damping="3000" armature="0"/>
      <geom type="box" size="0.2 0.14 0.05" pos="0 0 0.05" rgba="0.20 0.22 0.30 1" group="0"/>
      <geom type="box" size="0.04 0.04 1.25" pos="0 -0.08 1.3" rgba="0.30 0.30 0.33 1" group="0"/>
      <body name="lift" pos="0 0 0.0" gravcomp="1">
        <inertial pos="0 0 0.2" mass="10" diaginertia="0.5 0.5 0.5"/>
        <joint name="rail_z" type="slide" axis="0 0 1" range="{_f(*RAIL_Z_RANGE)}" damping="2200" armature="0"/>
        <geom type="box" size="0.12 0.05 0.05" pos="0 0.06 -0.05" rgba="0.20 0.22 0.30 1" group="0"/>
        <geom type="box" size="0.10 0.025 0.03" pos="{HEAD_CAMERA_X:.6g} -0.05 {HEAD_CAMERA_HEIGHT:.6g}" rgba="0.15 0.15 0.18 1" group="0"/>
        {cams}
        {_arm_xml()}
      </body>
    </body>
    {_bottle_xml(bt)}
  </worldbody>
  <contact>
    <pair geom1="bottle_capsule" geom2="support_board" {board_pair}/>
    {feet_pairs}
    <pair geom1="bottle_capsule" geom2="pad_left" {pad_pair}/>
    <pair geom1="bottle_capsule" geom2="pad_right" {pad_pair}/>
    <pair geom1="tip_left" geom2="support_board" {board_pair}/>
    <pair geom1="tip_right" geom2="support_board" {board_pair}/>
    <pair geom1="hand_collision" geom2="support_board" {board_pair}/>
    <pair geom1="hand_collision" geom2="upper_board" {board_pair}/>
    <pair geom1="bottle_capsule" geom2="floor_collision" {board_pair}/>
  </contact>
  <equality>
    <joint name="gripper_coupling" joint1="gripper_mirror" joint2="gripper" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <position name="act_rail_x" joint="rail_x" kp="40000" forcerange="-2500 2500" ctrlrange="{_f(*RAIL_X_RANGE)}"/>
    <position name="act_rail_z" joint="rail_z" kp="40000" forcerange="-2500 2500" ctrlrange="{_f(*RAIL_Z_RANGE)}"/>
    {arm_acts}
    <position name="act_gripper" joint="gripper" kp="{GRIPPER_KP}" kv="10" forcerange="-60 60" ctrlrange="0 {GRIPPER_OPEN}"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>
</mujoco>
"""
