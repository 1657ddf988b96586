<?xml version="1.0"?>
<!--
  Serial-equivalent model of the HPSM (hybrid parallel-serial micromanipulator).
  Assumed geometry (DESIGN.md section 3), units metres in the URDF as the format asks,
  millimetres everywhere else in this project:
    lower XY stage carries gimbal A at (q1, q2, 0);
    upper XY stage carries gimbal B at (q3, q4, h), h = 20 mm (upper_x joint origin);
    the tool passes through both gimbals; the insertion stage slides it along the axis;
    tip at d0 + q5 below A along the axis, d0 = 27 mm (tip joint origin).
  Serial chain: lower_x, lower_y, gimbal_theta1 (about -y), gimbal_theta2 (about x),
  insertion (along local -z). The upper stage is its own branch; its position follows
  from the chain analytically (controller/kinematics.py).
-->
<robot name="hpsm">
  <material name="stage"><color rgba="0.55 0.6 0.68 1"/></material>
  <material name="upper"><color rgba="0.45 0.52 0.75 1"/></material>
  <material name="needle"><color rgba="0.85 0.85 0.88 1"/></material>
  <material name="holder"><color rgba="0.3 0.3 0.35 1"/></material>

  <link name="base"/>

  <link name="lower_x_link">
    <visual><origin xyz="0 0 0.004"/><geometry><box size="0.05 0.012 0.004"/></geometry><material name="stage"/></visual>
  </link>
  <link name="lower_y_link">
    <visual><origin xyz="0 0 0.0"/><geometry><box size="0.012 0.03 0.003"/></geometry><material name="stage"/></visual>
  </link>
  <link name="gimbal_a_link"/>
  <link name="tool_holder_link">
    <visual><origin xyz="0 0 0.034"/><geometry><cylinder radius="0.0016" length="0.016"/></geometry><material name="holder"/></visual>
  </link>
  <link name="needle_link">
    <visual><origin xyz="0 0 0.0005"/><geometry><cylinder radius="0.000155" length="0.0535"/></geometry><material name="needle"/></visual>
  </link>
  <link name="tip_link"/>
  <link name="upper_x_link">
    <visual><origin xyz="0 0 0.004"/><geometry><box size="0.05 0.012 0.004"/></geometry><material name="upper"/></visual>
  </link>
  <link name="upper_y_link">
    <visual><origin xyz="0 0 0"/><geometry><box size="0.012 0.03 0.003"/></geometry><material name="upper"/></visual>
  </link>

  <joint name="lower_x" type="prismatic">
    <parent link="base"/><child link="lower_x_link"/>
    <origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.012" upper="0.012" effort="10" velocity="0.01"/>
  </joint>
  <joint name="lower_y" type="prismatic">
    <parent link="lower_x_link"/><child link="lower_y_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.012" upper="0.012" effort="10" velocity="0.01"/>
  </joint>
  <joint name="gimbal_theta1" type="revolute">
    <parent link="lower_y_link"/><child link="gimbal_a_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-0.6" upper="0.6" effort="10" velocity="1"/>
  </joint>
  <joint name="gimbal_theta2" type="revolute">
    <parent link="gimbal_a_link"/><child link="tool_holder_link"/>
    <origin xyz="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.6" upper="0.6" effort="10" velocity="1"/>
  </joint>
  <joint name="insertion" type="prismatic">
    <parent link="tool_holder_link"/><child link="needle_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-0.012" upper="0.012" effort="10" velocity="0.01"/>
  </joint>
  <joint name="tip" type="fixed">
    <parent link="needle_link"/><child link="tip_link"/>
    <origin xyz="0 0 -0.027"/>
  </joint>
  <joint name="upper_x" type="prismatic">
    <parent link="base"/><child link="upper_x_link"/>
    <origin xyz="0 0 0.020"/><axis xyz="1 0 0"/>
    <limit lower="-0.012" upper="0.012" effort="10" velocity="0.01"/>
  </joint>
  <joint name="upper_y" type="prismatic">
    <parent link="upper_x_link"/><child link="upper_y_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.012" upper="0.012" effort="10" velocity="0.01"/>
  </joint>
</robot>
