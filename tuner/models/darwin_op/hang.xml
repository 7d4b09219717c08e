<!-- The robot hung in the air by its torso (for identification): scene.xml plus a weld of the torso
     to a mocap "handle". tuner.sim.physical_robot puts the handle where the torso should hang (the
     walk_ready torso pose, lifted clear of the floor). The weld is MuJoCo's soft equality constraint
     (default solref 0.02 s), stiff against the robot's few newtons: the torso stays put within a
     fraction of a millimetre. The handle comes after the robot, so the robot's body ids are those of
     scene.xml. -->
<mujoco model="darwin_op_hung">
  <include file="scene.xml"/>

  <worldbody>
    <body name="handle" mocap="true"/>
  </worldbody>

  <equality>
    <weld name="hang" body1="handle" body2="torso" relpose="0 0 0 1 0 0 0"/>
  </equality>
</mujoco>
