<!-- droid_kitchen: a primitive-geom countertop kitchen for DROID-style joint-velocity control, MuJoCo 2.2.2.
  The arm + friction gripper are libero_goal.xml's (Franka Panda kinematics), mounted at (-0.55, 0, 0.92) facing +x.
  World frame: counter centre at x=0,y=0, counter top at z=0.9. Free objects have their origin at their bottom centre.
  Fixtures (mocap bodies, placed by the layout): an oven (+y side, opening toward the robot, door hinged on a vertical
  axis at its -y edge, q > 0 = open), a yellow drawer unit whose top board is the countertop shelf (slide joint,
  q > 0 = pulled out toward the robot), and a sink (a basin of box walls, -y side).
  Region sites (type box, size = half extents): an object is in/on a region when its body origin is inside the box.
  Collision bits as libero_goal: contype 1 counter/floor, 2 robot, 4 objects, 8 fixtures.
  Control: 15 Hz = 30 substeps of 1/450 s (the daemon sets the timestep to exactly 1/450 s). -->
<mujoco model="droid_kitchen">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0022222222222222222" integrator="Euler" cone="pyramidal" gravity="0 0 -9.81"/>
  <size njmax="300" nconmax="60" nstack="40000"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="0"/></visual>

  <custom>
    <numeric name="oven_closed_threshold_rad" data="0.1"/>
    <numeric name="drawer_closed_threshold_m" data="0.02"/>
    <numeric name="table_height_m" data="0.9"/>
  </custom>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0.1" armature="0.1" limited="true"/>
    <geom type="box" contype="0" conaffinity="0" rgba="0.7 0.7 0.7 1"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="link"><geom contype="2" conaffinity="13" condim="3" friction="1 0.005 0.0001" rgba="0.95 0.95 0.95 1"/></default>
    <default class="pad"><geom contype="2" conaffinity="13" condim="4" friction="1.5 0.02 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.2 0.2 0.2 1"/></default>
    <default class="finger">
      <joint type="slide" axis="0 1 0" range="0 0.04" damping="40" armature="0.01" solreflimit="0.004 1" solimplimit="0.95 0.99 0.001"/>
    </default>
    <default class="table"><geom contype="1" conaffinity="6" condim="3" friction="0.6 0.005 0.0001" rgba="0.75 0.6 0.45 1"/></default>
    <default class="object"><geom contype="4" conaffinity="15" condim="4" friction="1 0.01 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" density="700"/></default>
    <default class="fixture"><geom contype="8" conaffinity="6" condim="3" friction="1 0.005 0.0001" rgba="0.6 0.42 0.25 1"/></default>
  </default>

  <worldbody>
    <light name="top" directional="true" pos="0 0 3" dir="0 0 -1" diffuse="0.8 0.8 0.8" castshadow="false"/>
    <geom name="floor" class="table" type="plane" size="3 3 0.1" rgba="0.4 0.4 0.42 1"/>
    <!-- DROID's two exterior ZED cameras: left and right of the robot, looking at the counter -->
    <camera name="exterior_1_left" pos="-0.35 0.75 1.45" xyaxes="-0.9062 -0.4229 0 0.2187 -0.4686 0.8559" fovy="60"/>
    <camera name="exterior_2_left" pos="-0.35 -0.75 1.45" xyaxes="0.9062 -0.4229 0 0.2187 0.4686 0.8559" fovy="60"/>
    <body name="robot_base" pos="-0.55 0 0.92">
      <geom class="visual" type="box" size="0.1 0.1 0.46" pos="0 0 -0.46" rgba="0.3 0.3 0.3 1"/>
      <body name="link0">
        <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974" fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
        <geom class="link" name="link0_c" type="capsule" size="0.07" fromto="0 0 0.06 0 0 0.2"/>
        <body name="link1" pos="0 0 0.333">
          <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
          <joint name="joint1" range="-2.8973 2.8973"/>
          <geom class="link" name="link1_c" type="capsule" size="0.065" fromto="0 0 -0.12 0 0 -0.03"/>
          <body name="link2" quat="1 -1 0 0">
            <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
            <joint name="joint2" range="-1.7628 1.7628"/>
            <geom class="link" name="link2_c" type="capsule" size="0.065" fromto="0 0 0 0 -0.22 0"/>
            <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
              <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2" fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
              <joint name="joint3" range="-2.8973 2.8973"/>
              <geom class="link" name="link3_c" type="capsule" size="0.06" fromto="0 0 -0.11 0 0 -0.02"/>
              <geom class="link" name="link3_e" type="capsule" size="0.055" fromto="0.01 0 0 0.0825 0 0"/>
              <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
                <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2" fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
                <joint name="joint4" range="-3.0718 -0.0698"/>
                <geom class="link" name="link4_c" type="capsule" size="0.055" fromto="0 0 0 -0.06 0.09 0"/>
                <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                  <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2" fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
                  <joint name="joint5" range="-2.8973 2.8973"/>
                  <geom class="link" name="link5_c" type="capsule" size="0.05" fromto="0 0 -0.25 0 0 -0.06"/>
                  <geom class="link" name="link5_w" type="capsule" size="0.045" fromto="0 0.07 -0.12 0 0.07 -0.06"/>
                  <body name="link6" quat="1 1 0 0">
                    <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2" fullinertia="1.9640e-3 4.3540e-3 5.4330e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                    <joint name="joint6" range="-0.0175 3.7525"/>
                    <geom class="link" name="link6_c" type="capsule" size="0.045" fromto="0 0 -0.02 0.088 0 -0.02"/>
                    <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                      <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2" fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                      <joint name="joint7" range="-2.8973 2.8973"/>
                      <geom class="link" name="link7_c" type="capsule" size="0.04" fromto="0 0 0.0 0 0 0.08"/>
                      <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                        <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                        <geom class="link" name="hand_c" type="box" size="0.022 0.085 0.026" pos="0 0 0.032" rgba="0.9 0.9 0.9 1"/>
                        <site name="eef" pos="0 0 0.1034" size="0.004" rgba="1 0 0 1"/>
                        <camera name="wrist" pos="0.06 0 0.02" xyaxes="0 1 0 1 0 0" fovy="75"/>
                        <body name="finger_left_body" pos="0 0 0.0584">
                          <inertial mass="0.05" pos="0 0.01 0.03" diaginertia="1e-5 1e-5 1e-5"/>
                          <joint name="finger_left" class="finger"/>
                          <geom class="link" name="finger_left_link" size="0.01 0.008 0.016" pos="0 0.02 0.016"/>
                          <geom class="pad" name="finger_left_pad" size="0.01 0.006 0.025" pos="0 0.006 0.045"/>
                        </body>
                        <body name="finger_right_body" pos="0 0 0.0584" quat="0 0 0 1">
                          <inertial mass="0.05" pos="0 0.01 0.03" diaginertia="1e-5 1e-5 1e-5"/>
                          <joint name="finger_right" class="finger"/>
                          <geom class="link" name="finger_right_link" size="0.01 0.008 0.016" pos="0 0.02 0.016"/>
                          <geom class="pad" name="finger_right_pad" size="0.01 0.006 0.025" pos="0 0.006 0.045"/>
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

    <body name="counter" pos="0 0 0.9">
      <geom name="counter_top" class="table" size="0.5 0.65 0.025" pos="0 0 -0.025" rgba="0.85 0.83 0.78 1"/>
      <geom class="visual" size="0.5 0.65 0.425" pos="0 0 -0.475" rgba="0.55 0.4 0.3 1"/>
    </body>

    <!-- oven: box of walls, open front at x = -0.12 (body frame) facing the robot; door hinged at the -y edge -->
    <body name="oven" mocap="true" pos="0.10 0.33 0.9">
      <geom class="fixture" name="oven_bottom" size="0.12 0.12 0.01" pos="0 0 0.01" rgba="0.25 0.25 0.27 1"/>
      <geom class="fixture" name="oven_top" size="0.12 0.12 0.01" pos="0 0 0.21" rgba="0.25 0.25 0.27 1"/>
      <geom class="fixture" name="oven_back" size="0.01 0.12 0.11" pos="0.11 0 0.11" rgba="0.25 0.25 0.27 1"/>
      <geom class="fixture" name="oven_side_l" size="0.12 0.01 0.11" pos="0 0.11 0.11" rgba="0.25 0.25 0.27 1"/>
      <geom class="fixture" name="oven_side_r" size="0.12 0.01 0.11" pos="0 -0.11 0.11" rgba="0.25 0.25 0.27 1"/>
      <geom class="visual" size="0.1 0.1 0.002" pos="0 0 0.09" rgba="0.6 0.2 0.1 1"/>
      <body name="oven_door" pos="-0.125 -0.1 0">
        <joint name="oven_door_joint" axis="0 0 1" range="0 1.6" damping="0.3" frictionloss="0.05" armature="0.01"/>
        <inertial pos="-0.005 0.1 0.11" mass="0.6" diaginertia="0.004 0.003 0.002"/>
        <geom class="fixture" name="oven_door_panel" size="0.005 0.1 0.1" pos="-0.005 0.1 0.11" rgba="0.15 0.15 0.17 1"/>
        <geom class="visual" size="0.001 0.07 0.06" pos="-0.0105 0.1 0.12" rgba="0.4 0.45 0.5 1"/>
        <geom class="fixture" name="oven_door_handle" type="capsule" size="0.008" fromto="-0.035 0.17 0.05 -0.035 0.17 0.17" rgba="0.8 0.8 0.8 1"/>
        <geom class="fixture" name="oven_door_standoff_b" type="capsule" size="0.005" fromto="-0.01 0.17 0.05 -0.035 0.17 0.05" rgba="0.8 0.8 0.8 1"/>
        <geom class="fixture" name="oven_door_standoff_t" type="capsule" size="0.005" fromto="-0.01 0.17 0.17 -0.035 0.17 0.17" rgba="0.8 0.8 0.8 1"/>
      </body>
    </body>

    <!-- drawer unit: the yellow drawer slides out toward the robot (-x); its top board is the countertop shelf -->
    <body name="drawer_unit" mocap="true" pos="0.15 0 0.9">
      <geom class="fixture" name="unit_bottom" size="0.1 0.1 0.005" pos="0 0 0.005"/>
      <geom class="fixture" name="shelf_board" size="0.1 0.1 0.008" pos="0 0 0.132" rgba="0.9 0.88 0.8 1"/>
      <geom class="fixture" name="unit_back" size="0.005 0.1 0.062" pos="0.095 0 0.062"/>
      <geom class="fixture" name="unit_side_l" size="0.1 0.005 0.062" pos="0 0.095 0.062"/>
      <geom class="fixture" name="unit_side_r" size="0.1 0.005 0.062" pos="0 -0.095 0.062"/>
      <site name="shelf_region" type="box" size="0.09 0.09 0.03" pos="0 0 0.16" rgba="0 1 0 0"/>
      <body name="drawer" pos="0 0 0.01">
        <joint name="drawer_joint" type="slide" axis="-1 0 0" range="0 0.16" damping="6" frictionloss="1" armature="0.05"/>
        <inertial pos="0 0 0.03" mass="0.4" diaginertia="0.002 0.002 0.003"/>
        <geom class="fixture" name="drawer_bottom" size="0.088 0.085 0.003" pos="0 0 0.003" rgba="0.95 0.8 0.1 1"/>
        <geom class="fixture" name="drawer_front" size="0.006 0.092 0.055" pos="-0.094 0 0.055" rgba="0.95 0.8 0.1 1"/>
        <geom class="fixture" name="drawer_back" size="0.004 0.085 0.035" pos="0.084 0 0.035" rgba="0.95 0.8 0.1 1"/>
        <geom class="fixture" name="drawer_side_l" size="0.088 0.004 0.035" pos="0 0.081 0.035" rgba="0.95 0.8 0.1 1"/>
        <geom class="fixture" name="drawer_side_r" size="0.088 0.004 0.035" pos="0 -0.081 0.035" rgba="0.95 0.8 0.1 1"/>
        <geom class="fixture" name="drawer_handle" type="capsule" size="0.009" fromto="-0.16 -0.04 0.06 -0.16 0.04 0.06" rgba="0.8 0.8 0.8 1"/>
        <geom class="fixture" name="drawer_standoff_l" type="capsule" size="0.006" fromto="-0.1 0.04 0.06 -0.16 0.04 0.06" rgba="0.8 0.8 0.8 1"/>
        <geom class="fixture" name="drawer_standoff_r" type="capsule" size="0.006" fromto="-0.1 -0.04 0.06 -0.16 -0.04 0.06" rgba="0.8 0.8 0.8 1"/>
        <site name="drawer_handle" pos="-0.16 0 0.06" size="0.005" rgba="1 0 0 0"/>
        <site name="drawer_region" type="box" size="0.08 0.077 0.035" pos="0 0 0.035" rgba="0 1 0 0"/>
      </body>
    </body>

    <!-- sink: a basin of box walls on the counter -->
    <body name="sink" mocap="true" pos="0.06 -0.33 0.9">
      <geom class="fixture" name="sink_floor" size="0.1 0.1 0.005" pos="0 0 0.005" rgba="0.75 0.78 0.8 1"/>
      <geom class="fixture" name="sink_wall_px" size="0.005 0.1 0.03" pos="0.095 0 0.04" rgba="0.75 0.78 0.8 1"/>
      <geom class="fixture" name="sink_wall_nx" size="0.005 0.1 0.03" pos="-0.095 0 0.04" rgba="0.75 0.78 0.8 1"/>
      <geom class="fixture" name="sink_wall_py" size="0.09 0.005 0.03" pos="0 0.095 0.04" rgba="0.75 0.78 0.8 1"/>
      <geom class="fixture" name="sink_wall_ny" size="0.09 0.005 0.03" pos="0 -0.095 0.04" rgba="0.75 0.78 0.8 1"/>
      <geom class="visual" type="cylinder" size="0.012 0.001" pos="0 0 0.0105" rgba="0.3 0.3 0.3 1"/>
      <site name="sink_region" type="box" size="0.085 0.085 0.03" pos="0 0 0.03" rgba="0 0 1 0"/>
    </body>

    <!-- free objects (origin = bottom centre) -->
    <body name="white_bowl" pos="-0.12 -0.17 0.902">
      <freejoint name="white_bowl_joint"/>
      <geom class="object" name="bowl_base" size="0.05 0.05 0.004" pos="0 0 0.004" rgba="0.97 0.97 0.97 1"/>
      <geom class="object" name="bowl_wall_px" size="0.004 0.05 0.022" pos="0.046 0 0.03" rgba="0.97 0.97 0.97 1"/>
      <geom class="object" name="bowl_wall_nx" size="0.004 0.05 0.022" pos="-0.046 0 0.03" rgba="0.97 0.97 0.97 1"/>
      <geom class="object" name="bowl_wall_py" size="0.042 0.004 0.022" pos="0 0.046 0.03" rgba="0.97 0.97 0.97 1"/>
      <geom class="object" name="bowl_wall_ny" size="0.042 0.004 0.022" pos="0 -0.046 0.03" rgba="0.97 0.97 0.97 1"/>
    </body>
    <body name="tea_bag" pos="-0.12 0.14 0.902">
      <freejoint name="tea_bag_joint"/>
      <geom class="object" name="tea_bag_box" size="0.02 0.025 0.015" pos="0 0 0.015" density="250" rgba="0.85 0.75 0.55 1"/>
    </body>
  </worldbody>

  <contact>
    <exclude body1="link0" body2="link1"/>
  </contact>

  <equality>
    <joint name="finger_coupling" joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <motor name="act_joint1" joint="joint1" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="act_joint2" joint="joint2" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="act_joint3" joint="joint3" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="act_joint4" joint="joint4" ctrllimited="true" ctrlrange="-87 87"/>
    <motor name="act_joint5" joint="joint5" ctrllimited="true" ctrlrange="-12 12"/>
    <motor name="act_joint6" joint="joint6" ctrllimited="true" ctrlrange="-12 12"/>
    <motor name="act_joint7" joint="joint7" ctrllimited="true" ctrlrange="-12 12"/>
    <motor name="act_finger_left" joint="finger_left" gear="-1" ctrllimited="true" ctrlrange="-40 40"/>
    <motor name="act_finger_right" joint="finger_right" gear="-1" ctrllimited="true" ctrlrange="-40 40"/>
  </actuator>

  <keyframe>
    <!-- DROID reset joints [0, -pi/5, 0, -4pi/5, 0, 3pi/5, 0], gripper open, oven door open 1.2 rad, drawer closed -->
    <key name="home" qpos="0.000000 -0.628319 0.000000 -2.513274 0.000000 1.884956 0.000000 0.040000 0.040000 1.200000 0.000000 -0.120000 -0.170000 0.902000 1.000000 0.000000 0.000000 0.000000 -0.120000 0.140000 0.902000 1.000000 0.000000 0.000000 0.000000" ctrl="0 0 0 0 0 0 0 -25 -25"/>
  </keyframe>
</mujoco>
