<mujoco model="bottle_recovery_A_glass_amber">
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
    <geom name="floor" type="box" size="3.35 1.5 0.01" pos="1.8 0.4 -0.01" rgba="0.35 0.36 0.38 1" group="0"/>
    <geom name="floor_collision" type="plane" size="0 0 1" pos="0 0 0" group="3"/>
    <geom name="rail" type="box" size="2.35 0.05 0.02" pos="1.8 0 0.02" rgba="0.2 0.2 0.22 1" group="0"/>
    <geom name="board_0_0" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 0.24" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_1" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 0.57" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_2" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 0.9" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_3" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 1.23" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_4" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 1.56" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_5" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 1.89" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_0_6" type="box" size="0.45 0.225 0.01" pos="0.45 0.725 2.22" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="wall_0_l" type="box" size="0.01 0.225 1.125" pos="0 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="wall_0_r" type="box" size="0.01 0.225 1.125" pos="0.9 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="standing_0_0_0" type="cylinder" size="0.0325 0.1025" pos="0.11 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_0_1" type="cylinder" size="0.029 0.0825" pos="0.28 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_0_2" type="cylinder" size="0.0325 0.1025" pos="0.79 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_1_0" type="cylinder" size="0.029 0.0825" pos="0.11 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_1_1" type="cylinder" size="0.0325 0.1025" pos="0.45 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_1_2" type="cylinder" size="0.029 0.0825" pos="0.79 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_2_0" type="cylinder" size="0.0325 0.1025" pos="0.28 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_2_1" type="cylinder" size="0.029 0.0825" pos="0.45 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_2_2" type="cylinder" size="0.0325 0.1025" pos="0.79 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_3_0" type="cylinder" size="0.029 0.0825" pos="0.28 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_3_1" type="cylinder" size="0.0325 0.1025" pos="0.45 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_3_2" type="cylinder" size="0.029 0.0825" pos="0.62 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_4_0" type="cylinder" size="0.0325 0.1025" pos="0.11 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_4_1" type="cylinder" size="0.029 0.0825" pos="0.62 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_4_2" type="cylinder" size="0.0325 0.1025" pos="0.79 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_5_0" type="cylinder" size="0.029 0.0825" pos="0.11 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_0_5_1" type="cylinder" size="0.0325 0.1025" pos="0.45 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_0_5_2" type="cylinder" size="0.029 0.0825" pos="0.62 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="board_1_0" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 0.24" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_1" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 0.57" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_2" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 0.9" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_3" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 1.23" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_4" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 1.56" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_5" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 1.89" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_1_6" type="box" size="0.45 0.225 0.01" pos="1.35 0.725 2.22" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="wall_1_l" type="box" size="0.01 0.225 1.125" pos="0.9 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="wall_1_r" type="box" size="0.01 0.225 1.125" pos="1.8 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="standing_1_0_0" type="cylinder" size="0.029 0.0825" pos="1.01 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_0_1" type="cylinder" size="0.0325 0.1025" pos="1.18 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_0_2" type="cylinder" size="0.029 0.0825" pos="1.69 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_1_0" type="cylinder" size="0.0325 0.1025" pos="1.01 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_1_1" type="cylinder" size="0.029 0.0825" pos="1.35 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_1_2" type="cylinder" size="0.0325 0.1025" pos="1.69 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_2_0" type="cylinder" size="0.029 0.0825" pos="1.18 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_2_1" type="cylinder" size="0.0325 0.1025" pos="1.35 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_2_2" type="cylinder" size="0.029 0.0825" pos="1.69 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_3_0" type="cylinder" size="0.0325 0.1025" pos="1.18 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_3_1" type="cylinder" size="0.029 0.0825" pos="1.35 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_3_2" type="cylinder" size="0.0325 0.1025" pos="1.52 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_4_0" type="cylinder" size="0.029 0.0825" pos="1.01 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_4_1" type="cylinder" size="0.0325 0.1025" pos="1.52 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_4_2" type="cylinder" size="0.029 0.0825" pos="1.69 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_5_0" type="cylinder" size="0.0325 0.1025" pos="1.01 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_1_5_1" type="cylinder" size="0.029 0.0825" pos="1.35 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_1_5_2" type="cylinder" size="0.0325 0.1025" pos="1.52 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="board_2_0" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 0.24" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_1" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 0.57" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_2" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 0.9" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_3" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 1.23" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_4" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 1.56" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_5" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 1.89" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="board_2_6" type="box" size="0.45 0.225 0.01" pos="2.25 0.725 2.22" rgba="0.62 0.60 0.58 1" group="0"/>
    <geom name="wall_2_l" type="box" size="0.01 0.225 1.125" pos="1.8 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="wall_2_r" type="box" size="0.01 0.225 1.125" pos="2.7 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="standing_2_0_0" type="cylinder" size="0.0325 0.1025" pos="1.91 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_0_1" type="cylinder" size="0.029 0.0825" pos="2.08 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_0_2" type="cylinder" size="0.0325 0.1025" pos="2.59 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_1_0" type="cylinder" size="0.029 0.0825" pos="1.91 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_1_1" type="cylinder" size="0.0325 0.1025" pos="2.25 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_1_2" type="cylinder" size="0.029 0.0825" pos="2.59 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_2_0" type="cylinder" size="0.0325 0.1025" pos="2.08 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_2_1" type="cylinder" size="0.029 0.0825" pos="2.25 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_2_2" type="cylinder" size="0.0325 0.1025" pos="2.59 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_3_0" type="cylinder" size="0.029 0.0825" pos="2.08 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_3_1" type="cylinder" size="0.0325 0.1025" pos="2.25 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_3_2" type="cylinder" size="0.029 0.0825" pos="2.42 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_4_0" type="cylinder" size="0.0325 0.1025" pos="1.91 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_4_1" type="cylinder" size="0.029 0.0825" pos="2.42 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_4_2" type="cylinder" size="0.0325 0.1025" pos="2.59 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_5_0" type="cylinder" size="0.029 0.0825" pos="1.91 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_2_5_1" type="cylinder" size="0.0325 0.1025" pos="2.25 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_2_5_2" type="cylinder" size="0.029 0.0825" pos="2.42 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="board_3_0" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 0.24" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_1" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 0.57" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_2" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 0.9" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_3" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 1.23" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_4" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 1.56" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_5" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 1.89" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="board_3_6" type="box" size="0.45 0.225 0.01" pos="3.15 0.725 2.22" rgba="0.50 0.56 0.62 1" group="0"/>
    <geom name="wall_3_l" type="box" size="0.01 0.225 1.125" pos="2.7 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="wall_3_r" type="box" size="0.01 0.225 1.125" pos="3.6 0.725 1.125" rgba="0.45 0.45 0.48 1" group="0"/>
    <geom name="standing_3_0_0" type="cylinder" size="0.029 0.0825" pos="2.81 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_0_1" type="cylinder" size="0.0325 0.1025" pos="2.98 0.81 0.3525" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_0_2" type="cylinder" size="0.029 0.0825" pos="3.49 0.81 0.3325" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_1_0" type="cylinder" size="0.0325 0.1025" pos="2.81 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_1_1" type="cylinder" size="0.029 0.0825" pos="3.15 0.81 0.6625" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_1_2" type="cylinder" size="0.0325 0.1025" pos="3.49 0.81 0.6825" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_2_0" type="cylinder" size="0.029 0.0825" pos="2.98 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_2_1" type="cylinder" size="0.0325 0.1025" pos="3.15 0.81 1.0125" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_2_2" type="cylinder" size="0.029 0.0825" pos="3.49 0.81 0.9925" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_3_0" type="cylinder" size="0.0325 0.1025" pos="2.98 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_3_1" type="cylinder" size="0.029 0.0825" pos="3.15 0.81 1.3225" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_3_2" type="cylinder" size="0.0325 0.1025" pos="3.32 0.81 1.3425" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_4_0" type="cylinder" size="0.029 0.0825" pos="2.81 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_4_1" type="cylinder" size="0.0325 0.1025" pos="3.32 0.81 1.6725" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_4_2" type="cylinder" size="0.029 0.0825" pos="3.49 0.81 1.6525" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_5_0" type="cylinder" size="0.0325 0.1025" pos="2.81 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="standing_3_5_1" type="cylinder" size="0.029 0.0825" pos="3.15 0.81 1.9825" rgba="0.3 0.8 0.35 1" group="1"/>
    <geom name="standing_3_5_2" type="cylinder" size="0.0325 0.1025" pos="3.32 0.81 2.0025" rgba="0.45 0.7 0.95 1" group="1"/>
    <geom name="support_board" type="box" size="0.44 0.225 0.01" pos="0.45 0.725 0.57" group="3" friction="0.6 0.005 0.0001"/>
    <geom name="upper_board" type="box" size="0.44 0.225 0.01" pos="0.45 0.725 0.9" group="3" friction="0.6 0.005 0.0001"/>
    <body name="carriage" pos="0 0 0.04">
      <inertial pos="0 0 0.1" mass="25" diaginertia="2 2 2"/>
      <joint name="rail_x" type="slide" axis="1 0 0" range="-0.25 3.85" damping="3000" armature="0"/>
      <geom type="box" size="0.2 0.14 0.05" pos="0 0 0.05" rgba="0.20 0.22 0.30 1" group="0"/>
      <geom type="box" size="0.04 0.04 1.25" pos="0 -0.08 1.3" rgba="0.30 0.30 0.33 1" group="0"/>
      <body name="lift" pos="0 0 0.0" gravcomp="1">
        <inertial pos="0 0 0.2" mass="10" diaginertia="0.5 0.5 0.5"/>
        <joint name="rail_z" type="slide" axis="0 0 1" range="0 2" damping="2200" armature="0"/>
        <geom type="box" size="0.12 0.05 0.05" pos="0 0.06 -0.05" rgba="0.20 0.22 0.30 1" group="0"/>
        <geom type="box" size="0.10 0.025 0.03" pos="0.2 -0.05 0.25" rgba="0.15 0.15 0.18 1" group="0"/>
        <camera name="head_left" pos="0.14 -0.02 0.25" xyaxes="1 0 0 0 0.207912 0.978148" fovy="62"/>
        <camera name="head_right" pos="0.26 -0.02 0.25" xyaxes="1 0 0 0 0.207912 0.978148" fovy="62"/>
        <body name="link0" pos="0 0.12 0" quat="0.7071068 0 0 0.7071068" gravcomp="1">
          <inertial pos="0 0 0.1" mass="3.5" diaginertia="0.02 0.02 0.01"/>
          <geom type="cylinder" size="0.07 0.03" pos="0 0 0.03" rgba="0.25 0.25 0.28 1" group="0"/>
          <geom type="capsule" fromto="0 0 0.06 0 0 0.26" size="0.06" rgba="0.92 0.92 0.92 1" group="0"/>
          <body name="link1" pos="0 0 0.333" gravcomp="1">
            <inertial pos="0 -0.03 -0.07" mass="3.06" diaginertia="0.02 0.02 0.01"/>
            <joint name="arm_1" range="-2.8973 2.8973"/>
            <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06" rgba="0.92 0.92 0.92 1" group="0"/>
            <body name="link2" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
              <inertial pos="0 -0.07 0.03" mass="2.34" diaginertia="0.02 0.02 0.01"/>
              <joint name="arm_2" range="-1.7628 1.7628"/>
              <geom type="capsule" fromto="0 0 0 0 -0.25 0" size="0.055" rgba="0.92 0.92 0.92 1" group="0"/>
              <body name="link3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                <inertial pos="0.04 0.02 -0.07" mass="2.36" diaginertia="0.02 0.02 0.01"/>
                <joint name="arm_3" range="-2.8973 2.8973"/>
                <geom type="capsule" fromto="0 0 -0.08 0.0825 0 0" size="0.05" rgba="0.92 0.92 0.92 1" group="0"/>
                <body name="link4" pos="0.0825 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                  <inertial pos="-0.05 0.1 0.03" mass="2.38" diaginertia="0.02 0.02 0.01"/>
                  <joint name="arm_4" range="-3.0718 -0.0698"/>
                  <geom type="capsule" fromto="0 0 0 -0.0825 0.05 0" size="0.05" rgba="0.25 0.25 0.28 1" group="0"/>
                  <geom type="capsule" fromto="-0.0825 0.05 0 -0.0825 0.30 0" size="0.045" rgba="0.92 0.92 0.92 1" group="0"/>
                  <body name="link5" pos="-0.0825 0.384 0" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
                    <inertial pos="0 0.04 -0.1" mass="2.43" diaginertia="0.02 0.02 0.01"/>
                    <joint name="arm_5" range="-2.8973 2.8973"/>
                    <geom type="capsule" fromto="0 0 -0.06 0 0 0.02" size="0.045" rgba="0.92 0.92 0.92 1" group="0"/>
                    <body name="link6" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                      <inertial pos="0.06 0.01 0" mass="3.5" diaginertia="0.02 0.02 0.01"/>
                      <joint name="arm_6" range="-0.0175 3.7525"/>
                      <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" rgba="0.25 0.25 0.28 1" group="0"/>
                      <body name="link7" pos="0.088 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                        <inertial pos="0 0 0.08" mass="1.47" diaginertia="0.02 0.02 0.01"/>
                        <joint name="arm_7" range="-2.8973 2.8973"/>
                        <geom type="cylinder" fromto="0 0 0 0 0 0.08" size="0.04" rgba="0.92 0.92 0.92 1" group="0"/>
                        <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                          <inertial pos="0 0 0.03" mass="0.45" diaginertia="0.003 0.002 0.002"/>
                          <site name="ft_site" pos="0 0 0" size="0.01" group="4"/>
                          <site name="tcp" pos="0 0 0.0884" size="0.008" group="4"/>
                          <geom type="box" size="0.02 0.095 0.025" pos="0 0 0.03" rgba="0.92 0.92 0.92 1" group="0"/>
                          <geom name="hand_collision" type="capsule" fromto="0 -0.085 0.03 0 0.085 0.03" size="0.028" group="3"/>
                          <camera name="wrist" pos="0.065 0 0.02" xyaxes="0 1 0 0.939693 0 0.342020" fovy="75"/>
                          <geom type="box" size="0.012 0.02 0.012" pos="0.065 0 -0.006" rgba="0.25 0.25 0.28 1" group="0"/>
                          <body name="finger_left" pos="0 0 0.0584" gravcomp="1">
                            <inertial pos="0 0.006 0.03" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>
                            <joint name="gripper" type="slide" axis="0 1 0" range="0 0.045" armature="0.01" damping="2"/>
                            <geom type="box" size="0.015 0.006 0.026" pos="0 0.006 0.026" rgba="0.25 0.25 0.28 1" group="0"/>
                            <geom name="pad_left" type="box" size="0.015 0.006 0.022" pos="0 0.006 0.03" group="3"/>
                            <geom name="tip_left" type="sphere" size="0.006" pos="0 0.006 0.054" group="3"/>
                          </body>
                          <body name="finger_right" pos="0 0 0.0584" gravcomp="1">
                            <inertial pos="0 -0.006 0.03" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>
                            <joint name="gripper_mirror" type="slide" axis="0 -1 0" range="0 0.045" armature="0.01" damping="2"/>
                            <geom type="box" size="0.015 0.006 0.026" pos="0 -0.006 0.026" rgba="0.25 0.25 0.28 1" group="0"/>
                            <geom name="pad_right" type="box" size="0.015 0.006 0.022" pos="0 -0.006 0.03" group="3"/>
                            <geom name="tip_right" type="sphere" size="0.006" pos="0 -0.006 0.054" group="3"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="bottle" pos="0.45 0.61 0.62" quat="0.7071068 0 0.7071068 0">
      <freejoint name="bottle_free"/>
      <inertial pos="0 0 0" mass="0.75" diaginertia="0.00340706 0.00340706 0.000486"/>
      <geom name="bottle_capsule" type="capsule" size="0.036 0.05425" pos="0 0 -0.01825" group="3"/>
      <geom name="bottle_foot0" type="sphere" size="0.004" pos="0.03 0 -0.1085" group="3"/>
      <geom name="bottle_foot1" type="sphere" size="0.004" pos="1.83697e-18 0.03 -0.1085" group="3"/>
      <geom name="bottle_foot2" type="sphere" size="0.004" pos="-0.03 3.67394e-18 -0.1085" group="3"/>
      <geom name="bottle_foot3" type="sphere" size="0.004" pos="-5.51091e-18 -0.03 -0.1085" group="3"/>
      <geom name="bottle_body_vis" type="cylinder" size="0.036 0.08775" pos="0 0 -0.02475" rgba="0.6 0.3 0.08 1" group="1"/>
      <geom name="bottle_neck_vis" type="cylinder" size="0.0162 0.019125" pos="0 0 0.082125" rgba="0.6 0.3 0.08 1" group="1"/>
      <geom name="bottle_cap_vis" type="cylinder" size="0.01728 0.005625" pos="0 0 0.106875" rgba="0.85 0.1 0.1 1" group="1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="bottle_capsule" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_foot0" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_foot1" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_foot2" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_foot3" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_capsule" geom2="pad_left" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solimp="0.99 0.99 0.001" solreffriction="0.008 1"/>
    <pair geom1="bottle_capsule" geom2="pad_right" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solimp="0.99 0.99 0.001" solreffriction="0.008 1"/>
    <pair geom1="tip_left" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="tip_right" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="hand_collision" geom2="support_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="hand_collision" geom2="upper_board" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="bottle_capsule" geom2="floor_collision" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"/>
  </contact>
  <equality>
    <joint name="gripper_coupling" joint1="gripper_mirror" joint2="gripper" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <position name="act_rail_x" joint="rail_x" kp="40000" forcerange="-2500 2500" ctrlrange="-0.25 3.85"/>
    <position name="act_rail_z" joint="rail_z" kp="40000" forcerange="-2500 2500" ctrlrange="0 2"/>
    <position name="act_arm_1" joint="arm_1" kp="4500" kv="450" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act_arm_2" joint="arm_2" kp="4500" kv="450" forcerange="-87 87" ctrlrange="-1.7628 1.7628"/>
    <position name="act_arm_3" joint="arm_3" kp="3500" kv="350" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act_arm_4" joint="arm_4" kp="3500" kv="350" forcerange="-87 87" ctrlrange="-3.0718 -0.0698"/>
    <position name="act_arm_5" joint="arm_5" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act_arm_6" joint="arm_6" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position name="act_arm_7" joint="arm_7" kp="2000" kv="200" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position name="act_gripper" joint="gripper" kp="2400" kv="10" forcerange="-60 60" ctrlrange="0 0.045"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="ft_site"/>
    <torque name="wrist_torque" site="ft_site"/>
  </sensor>
</mujoco>
