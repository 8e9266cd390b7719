<!-- Franka Emika Panda built from MuJoCo primitives (authored for traj2action).
     Kinematics follow the published Panda joint frames and limits; visual and collision geometry are
     capsules and boxes, light enough that two 96x96 cameras render in a few milliseconds.
     Arm links are visual only (no collisions); the hand and the finger pads collide.
     Joints are driven by velocity servos (differential IK in traj2action.sim.panda), the fingers by
     force-limited position servos. -->
<mujoco model="panda">
  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" limited="true"/>
      <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.92 0.92 0.92 1" density="800"/>
      <default class="panda_dark">
        <geom rgba="0.25 0.25 0.27 1"/>
      </default>
      <default class="panda_finger">
        <joint type="slide" range="0 0.04" armature="0.01" damping="2"/>
        <geom type="box" contype="1" conaffinity="1" condim="4" friction="1.5 0.02 0.002"
              solref="0.004 1" solimp="0.95 0.99 0.001" rgba="0.2 0.2 0.22 1" density="1500"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="panda">
      <geom class="panda_dark" type="cylinder" size="0.07 0.05" pos="-0.04 0 0.05"/>
      <geom fromto="0 0 0.08 0 0 0.2" size="0.06"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom fromto="0 0 -0.12 0 0 0.0" size="0.06"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom fromto="0 0 0 0 -0.2 0" size="0.055"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <geom fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom class="panda_dark" fromto="0 0 -0.055 0 0 0.055" size="0.058"/>
              <geom fromto="0 0 0 -0.0825 0.1 0" size="0.052"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom fromto="0 0 -0.26 0 0 -0.02" size="0.05"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom class="panda_dark" fromto="0 0 -0.05 0 0 0.03" size="0.05"/>
                  <geom fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom class="panda_dark" fromto="0 0 -0.04 0 0 0.09" size="0.045"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <geom type="box" size="0.025 0.1 0.025" pos="0 0 0.035" contype="1" conaffinity="1"/>
                      <geom class="panda_dark" type="cylinder" size="0.04 0.008" pos="0 0 0.005"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="1 0 0 0" group="4"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="finger_joint1" class="panda_finger" axis="0 1 0"/>
                        <geom class="panda_finger" size="0.011 0.006 0.026" pos="0 0.006 0.045"/>
                        <geom class="panda_finger" size="0.011 0.007 0.012" pos="0 0.017 0.012"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="finger_joint2" class="panda_finger" axis="0 -1 0"/>
                        <geom class="panda_finger" size="0.011 0.006 0.026" pos="0 -0.006 0.045"/>
                        <geom class="panda_finger" size="0.011 0.007 0.012" pos="0 -0.017 0.012"/>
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
  </worldbody>
  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>
  <actuator>
    <velocity name="act_joint1" joint="joint1" kv="300" forcerange="-87 87"/>
    <velocity name="act_joint2" joint="joint2" kv="300" forcerange="-87 87"/>
    <velocity name="act_joint3" joint="joint3" kv="300" forcerange="-87 87"/>
    <velocity name="act_joint4" joint="joint4" kv="300" forcerange="-87 87"/>
    <velocity name="act_joint5" joint="joint5" kv="60" forcerange="-12 12"/>
    <velocity name="act_joint6" joint="joint6" kv="60" forcerange="-12 12"/>
    <velocity name="act_joint7" joint="joint7" kv="60" forcerange="-12 12"/>
    <position name="act_finger1" joint="finger_joint1" kp="400" kv="10" ctrlrange="0 0.04" forcerange="-25 25"/>
    <position name="act_finger2" joint="finger_joint2" kp="400" kv="10" ctrlrange="0 0.04" forcerange="-25 25"/>
  </actuator>
</mujoco>
