<!--
  DARwIn-OP (ROBOTIS OP) humanoid, written for the gait tuner from published figures
  (shared/facts/darwin-op-model.md; source tags in README.md). Robot only: scene.xml adds the floor.

  Conventions (DESIGN.md §2):
  - Frames FLU (x forward, y left, z up); the torso origin T is on the mid-plane at shoulder-axis height.
  - Joint coordinate = servo coordinate: every hinge axis is the servo+ axis of tuner.darwin.JOINTS,
    so qpos = servo angle and qpos 0 = servo value 2048. The arm and head links are built so that
    qpos 0 is the servo-zero pose: upper arm abducted 45 deg, forearm bent 90 deg forward,
    head pitched 45 deg down (each link's body quat is the inverse of that offset).
  - Actuators are in Dynamixel ID order 1..20. qpos cannot be (a kinematic tree lists each limb's
    joints together): tuner.sim.model.joint_qpos_adr() gives the ID-order addresses.
  - Masses, centres of mass and inertias: WB-P, per link, right side mirrored (y, Ixy, Iyz negated).
-->
<mujoco model="darwin_op">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="darwin">
      <default class="mx28">
        <!-- MX-28 at P = 32 (tuner/models/darwin_op/profile.toml, the one source; the code rewrites
             these from it and tests/test_model.py keeps them equal): the P term kt·V·H·P/R clipped at
             the full-duty stall torque kt·V·max_duty/R, back-EMF kt·ke/R + viscous friction as joint
             damping, gear-train Coulomb friction as frictionloss, reflected rotor inertia as armature. -->
        <joint type="hinge" damping="0.4391" armature="0.004" frictionloss="0.05"/>
        <position kp="12.644" forcerange="-2.407 2.407" inheritrange="1"/>
        <default class="mx28_arm">
          <!-- The arms run at P = 8 (the ROBOTIS walking engine's soft arms): a quarter of the stiffness. -->
          <position kp="3.161"/>
        </default>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
        <default class="servo">
          <geom type="box" size="0.0178 0.0253 0.0178" material="servo"/>
        </default>
      </default>
      <default class="collision">
        <geom group="3" density="0" rgba="0.8 0.3 0.3 0.4" solref="0.01 1"/>
        <default class="foot">
          <geom type="box" size="0.052 0.033 0.0065" priority="1" friction="1 0.005 0.0001"
            rgba="0.2 0.6 0.9 0.4"/>
        </default>
      </default>
      <site group="4" rgba="1 0.8 0 1" size="0.005"/>
    </default>
  </default>

  <asset>
    <material name="shell" rgba="0.92 0.92 0.95 1"/>
    <material name="frame" rgba="0.55 0.58 0.62 1"/>
    <material name="servo" rgba="0.12 0.12 0.14 1"/>
    <material name="eye" rgba="0.2 0.5 1 1"/>
    <material name="sole" rgba="0.25 0.25 0.28 1"/>
  </asset>

  <worldbody>
    <body name="torso" pos="0.005 0 0.3417" childclass="darwin">
      <freejoint name="root"/>
      <!-- WB-P mass and inertia; the CoM (-0.050, 0, -0.080) is an ESTIMATE (facts §2.3:
           the ROBOTIS URDF puts it at about (-0.019, -0.003, -0.039)). -->
      <inertial pos="-0.050 0 -0.080" mass="0.975599"
        fullinertia="3.1082e-3 6.3788e-3 5.3316e-3 -2.546e-4 2.0318e-3 1.642e-4"/>
      <geom name="torso_visual" class="visual" type="box" pos="-0.012 0 -0.045" size="0.046 0.060 0.060"
        material="shell"/>
      <geom class="visual" type="box" pos="0.036 0 -0.030" size="0.004 0.040 0.040" material="frame"/>
      <geom class="visual" type="box" pos="-0.064 0 -0.050" size="0.007 0.040 0.035" material="servo"/>
      <geom class="visual" type="box" pos="-0.010 0 -0.108" size="0.035 0.055 0.004" material="frame"/>
      <geom name="torso_collision" class="collision" type="box" pos="-0.012 0 -0.045" size="0.048 0.062 0.062"/>
      <!-- IMU (the CM-730's gyro and accelerometer): placement in the torso is an ESTIMATE. -->
      <site name="imu" pos="-0.010 0 -0.040"/>
      <camera name="track" mode="trackcom" pos="0.7 -0.7 0.05" xyaxes="0.7071 0.7071 0 -0.123 0.123 0.985"/>

      <!-- Right arm: IDs 1 (shoulder pitch), 3 (shoulder roll), 5 (elbow). -->
      <body name="r_shoulder_link" pos="0 -0.082 0">
        <inertial pos="0.0126 -0.0014 -0.0135" mass="0.025913"
          fullinertia="5.48e-6 9.78e-6 10.51e-6 0.45e-6 0.33e-6 -1.69e-6"/>
        <joint name="r_shoulder_pitch" class="mx28" axis="0 -1 0" range="-3.14 3.14"/>
        <geom class="visual" type="box" pos="0.004 -0.004 -0.008" size="0.014 0.008 0.016" material="frame"/>
        <body name="r_upper_arm" pos="0 0 -0.016" quat="0.9238795325 -0.3826834324 0 0">
          <inertial pos="0.0007 -0.0007 -0.0362" mass="0.168377"
            fullinertia="113.41e-6 122.03e-6 38.09e-6 0.88e-6 1.83e-6 2.08e-6"/>
          <joint name="r_shoulder_roll" class="mx28" axis="-1 0 0" range="-1.309 2.356"/>
          <geom class="servo" pos="0.004 0 -0.034" size="0.0178 0.0178 0.0253"/>
          <geom class="visual" type="box" pos="0.004 0 -0.006" size="0.012 0.014 0.006" material="frame"/>
          <geom class="collision" type="capsule" fromto="0.002 0 -0.012 0.006 0 -0.050" size="0.019"/>
          <body name="r_forearm" pos="0.016 0 -0.060" quat="0.7071067812 0 -0.7071067812 0">
            <inertial pos="-0.0135 -0.0067 -0.0458" mass="0.059289"
              fullinertia="86.85e-6 86.86e-6 21.19e-6 -0.44e-6 -6.49e-6 -5.30e-6"/>
            <joint name="r_elbow" class="mx28" axis="0 -1 0" range="-1.658 1.222"/>
            <geom class="visual" type="capsule" fromto="-0.014 0 -0.012 -0.014 0 -0.100" size="0.015"
              material="shell"/>
            <geom class="visual" type="sphere" pos="-0.014 0 -0.112" size="0.012" material="frame"/>
            <geom class="collision" type="capsule" fromto="-0.014 0 -0.014 -0.014 0 -0.108" size="0.016"/>
          </body>
        </body>
      </body>

      <!-- Left arm: IDs 2, 4, 6. -->
      <body name="l_shoulder_link" pos="0 0.082 0">
        <inertial pos="0.0126 0.0014 -0.0135" mass="0.025913"
          fullinertia="5.48e-6 9.78e-6 10.51e-6 -0.45e-6 0.33e-6 1.69e-6"/>
        <joint name="l_shoulder_pitch" class="mx28" axis="0 1 0" range="-3.14 2.85"/>
        <geom class="visual" type="box" pos="0.004 0.004 -0.008" size="0.014 0.008 0.016" material="frame"/>
        <body name="l_upper_arm" pos="0 0 -0.016" quat="0.9238795325 0.3826834324 0 0">
          <inertial pos="0.0007 0.0007 -0.0362" mass="0.168377"
            fullinertia="113.41e-6 122.03e-6 38.09e-6 -0.88e-6 1.83e-6 -2.08e-6"/>
          <joint name="l_shoulder_roll" class="mx28" axis="-1 0 0" range="-2.356 1.309"/>
          <geom class="servo" pos="0.004 0 -0.034" size="0.0178 0.0178 0.0253"/>
          <geom class="visual" type="box" pos="0.004 0 -0.006" size="0.012 0.014 0.006" material="frame"/>
          <geom class="collision" type="capsule" fromto="0.002 0 -0.012 0.006 0 -0.050" size="0.019"/>
          <body name="l_forearm" pos="0.016 0 -0.060" quat="0.7071067812 0 -0.7071067812 0">
            <inertial pos="-0.0135 0.0067 -0.0458" mass="0.059289"
              fullinertia="86.85e-6 86.86e-6 21.19e-6 0.44e-6 -6.49e-6 5.30e-6"/>
            <joint name="l_elbow" class="mx28" axis="0 1 0" range="-1.222 1.658"/>
            <geom class="visual" type="capsule" fromto="-0.014 0 -0.012 -0.014 0 -0.100" size="0.015"
              material="shell"/>
            <geom class="visual" type="sphere" pos="-0.014 0 -0.112" size="0.012" material="frame"/>
            <geom class="collision" type="capsule" fromto="-0.014 0 -0.014 -0.014 0 -0.108" size="0.016"/>
          </body>
        </body>
      </body>

      <!-- Right leg: IDs 7 (hip yaw), 9 (hip roll), 11 (hip pitch), 13 (knee), 15 (ankle pitch),
           17 (ankle roll). Hip centre 5 mm behind and 0.1222 m below T; yaw, roll and pitch axes
           meet there; ankle pitch and roll meet at the ankle. -->
      <body name="r_hip_yaw_link" pos="-0.005 -0.037 -0.1222">
        <!-- WB-P puts this CoM 18.4 mm forward; the ROBOTIS URDF 18.4 mm up (doubtful, 27 g). -->
        <inertial pos="0.0184 -0.0005 0" mass="0.027069"
          fullinertia="6.18e-6 15.02e-6 11.33e-6 0 -0.73e-6 0"/>
        <joint name="r_hip_yaw" class="mx28" axis="0 0 -1" range="-2.147 0.925"/>
        <geom class="visual" type="box" pos="0 0 0.012" size="0.014 0.016 0.004" material="frame"/>
        <body name="r_hip_roll_link">
          <inertial pos="-0.0182 -0.0001 -0.0139" mass="0.167108"
            fullinertia="41.88e-6 122.60e-6 110.67e-6 -0.81e-6 -7.16e-6 -0.71e-6"/>
          <joint name="r_hip_roll" class="mx28" axis="-1 0 0" range="-0.785 1.030"/>
          <geom class="servo" pos="-0.016 0 -0.004" size="0.0253 0.0178 0.0178"/>
          <geom class="collision" type="box" pos="-0.016 0 -0.004" size="0.025 0.018 0.018"/>
          <body name="r_thigh">
            <inertial pos="0.0007 0.0003 -0.0630" mass="0.119043"
              fullinertia="114.94e-6 97.95e-6 32.85e-6 0.21e-6 -1.95e-6 -1.21e-6"/>
            <joint name="r_hip_pitch" class="mx28" axis="0 1 0" range="-1.745 0.506"/>
            <geom class="visual" type="box" pos="0 0 -0.036" size="0.014 0.020 0.020" material="shell"/>
            <geom class="servo" pos="0 0 -0.072" size="0.0178 0.0178 0.0253"/>
            <geom class="collision" type="capsule" fromto="0 0 -0.022 0 0 -0.074" size="0.021"/>
            <body name="r_shin" pos="0 0 -0.093">
              <inertial pos="0.0065 0.0006 -0.0540" mass="0.070310"
                fullinertia="113.52e-6 93.37e-6 46.30e-6 0.24e-6 -12.86e-6 0.94e-6"/>
              <joint name="r_knee" class="mx28" axis="0 1 0" range="-0.105 2.269"/>
              <geom class="visual" type="box" pos="0.004 0 -0.046" size="0.012 0.020 0.032" material="shell"/>
              <geom class="collision" type="capsule" fromto="0.002 0 -0.016 0.002 0 -0.074" size="0.019"/>
              <body name="r_ankle_link" pos="0 0 -0.093">
                <inertial pos="-0.0185 0.0002 0.0139" mass="0.167108"
                  fullinertia="41.87e-6 120.79e-6 108.85e-6 0.39e-6 7.08e-6 0.80e-6"/>
                <joint name="r_ankle_pitch" class="mx28" axis="0 -1 0" range="-1.257 1.396"/>
                <geom class="servo" pos="-0.016 0 0.004" size="0.0253 0.0178 0.0178"/>
                <geom class="collision" type="box" pos="-0.016 0 0.004" size="0.025 0.018 0.018"/>
                <body name="r_foot">
                  <inertial pos="-0.0005 -0.0095 -0.0260" mass="0.079446"
                    fullinertia="35.84e-6 68.33e-6 87.89e-6 -0.22e-6 0.98e-6 -2.53e-6"/>
                  <joint name="r_ankle_roll" class="mx28" axis="1 0 0" range="-0.768 1.100"/>
                  <geom class="visual" type="box" pos="-0.004 -0.002 -0.016" size="0.018 0.020 0.004"
                    material="frame"/>
                  <geom class="visual" type="box" pos="0 -0.011 -0.027" size="0.052 0.033 0.0065"
                    material="sole"/>
                  <!-- Sole: 0.104 x 0.066 m, 0.0335 m below the ankle, inner edge 0.022 m and front
                       edge 0.052 m from the ankle axis (facts §3.1). -->
                  <geom name="r_sole" class="foot" pos="0 -0.011 -0.027"/>
                  <site name="r_sole_centre" pos="0 -0.011 -0.0335"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- Left leg: IDs 8, 10, 12, 14, 16, 18. -->
      <body name="l_hip_yaw_link" pos="-0.005 0.037 -0.1222">
        <inertial pos="0.0184 0.0005 0" mass="0.027069"
          fullinertia="6.18e-6 15.02e-6 11.33e-6 0 -0.73e-6 0"/>
        <joint name="l_hip_yaw" class="mx28" axis="0 0 -1" range="-0.925 2.147"/>
        <geom class="visual" type="box" pos="0 0 0.012" size="0.014 0.016 0.004" material="frame"/>
        <body name="l_hip_roll_link">
          <inertial pos="-0.0182 0.0001 -0.0139" mass="0.167108"
            fullinertia="41.88e-6 122.60e-6 110.67e-6 0.81e-6 -7.16e-6 0.71e-6"/>
          <joint name="l_hip_roll" class="mx28" axis="-1 0 0" range="-1.030 0.785"/>
          <geom class="servo" pos="-0.016 0 -0.004" size="0.0253 0.0178 0.0178"/>
          <geom class="collision" type="box" pos="-0.016 0 -0.004" size="0.025 0.018 0.018"/>
          <body name="l_thigh">
            <inertial pos="0.0007 -0.0003 -0.0630" mass="0.119043"
              fullinertia="114.94e-6 97.95e-6 32.85e-6 -0.21e-6 -1.95e-6 1.21e-6"/>
            <joint name="l_hip_pitch" class="mx28" axis="0 -1 0" range="-0.506 1.745"/>
            <geom class="visual" type="box" pos="0 0 -0.036" size="0.014 0.020 0.020" material="shell"/>
            <geom class="servo" pos="0 0 -0.072" size="0.0178 0.0178 0.0253"/>
            <geom class="collision" type="capsule" fromto="0 0 -0.022 0 0 -0.074" size="0.021"/>
            <body name="l_shin" pos="0 0 -0.093">
              <inertial pos="0.0065 -0.0006 -0.0540" mass="0.070310"
                fullinertia="113.52e-6 93.37e-6 46.30e-6 -0.24e-6 -12.86e-6 -0.94e-6"/>
              <joint name="l_knee" class="mx28" axis="0 -1 0" range="-2.269 0.105"/>
              <geom class="visual" type="box" pos="0.004 0 -0.046" size="0.012 0.020 0.032" material="shell"/>
              <geom class="collision" type="capsule" fromto="0.002 0 -0.016 0.002 0 -0.074" size="0.019"/>
              <body name="l_ankle_link" pos="0 0 -0.093">
                <inertial pos="-0.0185 -0.0002 0.0139" mass="0.167108"
                  fullinertia="41.87e-6 120.79e-6 108.85e-6 -0.39e-6 7.08e-6 -0.80e-6"/>
                <joint name="l_ankle_pitch" class="mx28" axis="0 1 0" range="-1.396 1.257"/>
                <geom class="servo" pos="-0.016 0 0.004" size="0.0253 0.0178 0.0178"/>
                <geom class="collision" type="box" pos="-0.016 0 0.004" size="0.025 0.018 0.018"/>
                <body name="l_foot">
                  <inertial pos="-0.0005 0.0095 -0.0260" mass="0.079446"
                    fullinertia="35.84e-6 68.33e-6 87.89e-6 0.22e-6 0.98e-6 2.53e-6"/>
                  <joint name="l_ankle_roll" class="mx28" axis="1 0 0" range="-1.100 0.768"/>
                  <geom class="visual" type="box" pos="-0.004 0.002 -0.016" size="0.018 0.020 0.004"
                    material="frame"/>
                  <geom class="visual" type="box" pos="0 0.011 -0.027" size="0.052 0.033 0.0065"
                    material="sole"/>
                  <geom name="l_sole" class="foot" pos="0 0.011 -0.027"/>
                  <site name="l_sole_centre" pos="0 0.011 -0.0335"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- Head: IDs 19 (pan) and 20 (tilt); both axes meet 0.051 m above T. -->
      <body name="neck" pos="0 0 0.051">
        <inertial pos="-0.0166 -0.0007 0.0014" mass="0.024358"
          fullinertia="11.38e-6 5.14e-6 8.19e-6 -0.02e-6 -0.19e-6 -0.58e-6"/>
        <joint name="head_pan" class="mx28" axis="0 0 1" range="-1.571 1.571"/>
        <geom class="visual" type="cylinder" pos="0 0 -0.020" size="0.014 0.012" material="servo"/>
        <body name="head" quat="0.9238795325 0 0.3826834324 0">
          <inertial pos="0.0077 0.0001 0.0186" mass="0.158042"
            fullinertia="115.84e-6 123.97e-6 117.84e-6 -0.08e-6 12.20e-6 0.78e-6"/>
          <joint name="head_tilt" class="mx28" axis="0 -1 0" range="-0.436 0.960"/>
          <geom class="visual" type="box" pos="0.004 0 0.024" size="0.034 0.040 0.032" material="shell"/>
          <geom class="visual" type="cylinder" pos="0.038 0.018 0.030" quat="0.7071067812 0 0.7071067812 0"
            size="0.009 0.002" material="eye"/>
          <geom class="visual" type="cylinder" pos="0.038 -0.018 0.030" quat="0.7071067812 0 0.7071067812 0"
            size="0.009 0.002" material="eye"/>
          <geom class="collision" type="capsule" pos="0.004 0 0.022" quat="0.7071067812 0.7071067812 0 0"
            size="0.038 0.009"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- Links whose collision shapes sit side by side but are not parent and child. -->
    <exclude body1="torso" body2="r_upper_arm"/>
    <exclude body1="torso" body2="l_upper_arm"/>
    <exclude body1="torso" body2="r_hip_roll_link"/>
    <exclude body1="torso" body2="l_hip_roll_link"/>
    <exclude body1="torso" body2="r_thigh"/>
    <exclude body1="torso" body2="l_thigh"/>
    <exclude body1="torso" body2="head"/>
    <exclude body1="r_shin" body2="r_foot"/>
    <exclude body1="l_shin" body2="l_foot"/>
  </contact>

  <actuator>
    <!-- One MX-28 per joint, Dynamixel ID order 1..20; ctrl = goal servo angle (rad). -->
    <position name="r_shoulder_pitch" class="mx28_arm" joint="r_shoulder_pitch"/>
    <position name="l_shoulder_pitch" class="mx28_arm" joint="l_shoulder_pitch"/>
    <position name="r_shoulder_roll" class="mx28_arm" joint="r_shoulder_roll"/>
    <position name="l_shoulder_roll" class="mx28_arm" joint="l_shoulder_roll"/>
    <position name="r_elbow" class="mx28_arm" joint="r_elbow"/>
    <position name="l_elbow" class="mx28_arm" joint="l_elbow"/>
    <position name="r_hip_yaw" class="mx28" joint="r_hip_yaw"/>
    <position name="l_hip_yaw" class="mx28" joint="l_hip_yaw"/>
    <position name="r_hip_roll" class="mx28" joint="r_hip_roll"/>
    <position name="l_hip_roll" class="mx28" joint="l_hip_roll"/>
    <position name="r_hip_pitch" class="mx28" joint="r_hip_pitch"/>
    <position name="l_hip_pitch" class="mx28" joint="l_hip_pitch"/>
    <position name="r_knee" class="mx28" joint="r_knee"/>
    <position name="l_knee" class="mx28" joint="l_knee"/>
    <position name="r_ankle_pitch" class="mx28" joint="r_ankle_pitch"/>
    <position name="l_ankle_pitch" class="mx28" joint="l_ankle_pitch"/>
    <position name="r_ankle_roll" class="mx28" joint="r_ankle_roll"/>
    <position name="l_ankle_roll" class="mx28" joint="l_ankle_roll"/>
    <position name="head_pan" class="mx28" joint="head_pan"/>
    <position name="head_tilt" class="mx28" joint="head_tilt"/>
  </actuator>

  <keyframe>
    <!-- Soles flat on the floor at z = 0, their midpoint at the origin (tuner.sim.model.standing_qpos).
         qpos is in tree order (see the header), ctrl in ID order 1..20. -->
    <!-- Every servo at 2048: straight legs, arms abducted 45 deg, elbows bent 90 deg, head down 45 deg. -->
    <key name="home"
      qpos="0.005 0 0.3417 1 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0"
      ctrl="0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0"/>
    <!-- The default gait's first pose, tuner.gait.plan(tuner.gait.GaitParams()).q[0] (knee 50 deg,
         19 deg body pitch, arms and head as tuner.darwin.WALK_POSE_UPPER_BODY); regenerate it when
         the default gait changes (README "Keyframes"; tests/test_model.py checks it). -->
    <key name="walk_ready"
      qpos="0.037881 -0.003 0.316001 0.990629 0 0.13658 0 -0.843779 -0.311943 0.511381 0.721048 0.306829 -0.516495 -0.004884 -0.017374 -0.739189 0.93026 0.46513 -0.018047 -0.004884 -0.017374 0.739189 -0.93026 -0.46513 -0.018047 0 0.698132"
      ctrl="-0.843779 0.721048 -0.311943 0.306829 0.511381 -0.516495 -0.004884 -0.004884 -0.017374 -0.017374 -0.739189 0.739189 0.93026 -0.93026 0.46513 -0.46513 -0.018047 -0.018047 0 0.698132"/>
  </keyframe>

  <sensor>
    <gyro name="gyro" site="imu"/>
    <accelerometer name="accelerometer" site="imu"/>
    <framequat name="orientation" objtype="site" objname="imu"/>
  </sensor>
</mujoco>
