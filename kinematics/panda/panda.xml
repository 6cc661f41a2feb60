<!--
  Franka Emika Panda, written for osvp-jax from Franka's published kinematic parameters.

  Modified (Craig) Denavit-Hartenberg parameters, frame i relative to frame i-1:
      T = RotX(alpha) * TransX(a) * RotZ(theta_i) * TransZ(d)
      joint   a [m]     d [m]    alpha [rad]
        1     0         0.333     0
        2     0         0         -pi/2
        3     0         0.316     pi/2
        4     0.0825    0         pi/2
        5    -0.0825    0.384    -pi/2
        6     0         0         pi/2
        7     0.088     0         pi/2
   flange     0         0.107     0
  So body i sits at pos = (a, -sin(alpha) d, cos(alpha) d) with quat = RotX(alpha); the frame of body
  link<i> is DH frame i (Franka's convention, and the same frames as the MuJoCo Menagerie model's bodies).

  hand:  the Franka Hand on the flange, rotated -pi/4 about the flange z axis (Franka's convention).
  fingers: fixed, closed (the planner never grasps).
  camera: eye-in-hand RealSense D435i on a bracket clamped to the hand (see kinematics/README.md):
      the optical centre of the depth imager is 0.066 m along hand +x, 0.0175 m along hand -y and
      0.035 m along hand +z; optical axis (+z) parallel to the hand's approach axis (+z); image +x along
      hand +y, image +y (down) along hand -x.  The site "camera" is this OpenCV-style optical frame; the
      MuJoCo <camera> "depth_camera" is the same frame turned by pi about x (MuJoCo cameras look along -z).

  Joint position limits [rad] are the joints' ranges; velocity limits [rad/s] are the custom numeric
  "velocity_limits". The keyframe "home" is Franka's ready pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4).
  The geoms are coarse capsules for viewing only (contype 0); the collision model is the sphere set in
  panda_spheres.json.
-->
<mujoco model="osvp_panda">
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>

  <default>
    <joint type="hinge" axis="0 0 1" range="-2.8973 2.8973" armature="0.1" damping="1"/>
    <geom type="capsule" contype="0" conaffinity="0" group="1" density="1000" rgba="0.95 0.95 0.95 1"/>
    <default class="dark">
      <geom rgba="0.25 0.25 0.25 1"/>
    </default>
  </default>

  <custom>
    <numeric name="velocity_limits" data="2.175 2.175 2.175 2.175 2.61 2.61 2.61"/>
  </custom>

  <worldbody>
    <body name="link0">
      <geom fromto="-0.08 0 0.07 0 0 0.07" size="0.07"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1"/>
        <geom fromto="0 0 -0.137 0 0 0" size="0.055"/>
        <geom fromto="0 0 0 0 -0.074 0" size="0.055"/>
        <body name="link2" quat="0.70710678118654757 -0.70710678118654757 0 0">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom fromto="0 0 0 0 0 0.074" size="0.055"/>
          <geom fromto="0 0 0 0 -0.139 0" size="0.055"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678118654757 0.70710678118654757 0 0">
            <joint name="joint3"/>
            <geom fromto="0 0 -0.066 0 0 0" size="0.055"/>
            <geom fromto="0 0 0 0.083 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678118654757 0.70710678118654757 0 0">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom fromto="0 0 0 0 0 0.056" size="0.055"/>
              <geom fromto="0 0 0 -0.083 0.069 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678118654757 -0.70710678118654757 0 0">
                <joint name="joint5"/>
                <geom fromto="0 0 -0.21 0 0 -0.14" size="0.05"/>
                <geom fromto="0 0.075 -0.15 0 0.075 0" size="0.045"/>
                <body name="link6" quat="0.70710678118654757 0.70710678118654757 0 0">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom fromto="0 0 0 0.088 0 0" size="0.05"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678118654757 0.70710678118654757 0 0">
                    <joint name="joint7"/>
                    <geom class="dark" type="sphere" pos="0.02 0.02 0.075" size="0.05"/>
                    <body name="hand" pos="0 0 0.107" quat="0.92387953251128674 0 0 -0.38268343236508978">
                      <geom type="box" pos="0 0 0.02" size="0.032 0.1 0.046"/>
                      <site name="camera" pos="0.066 -0.0175 0.035" quat="0.70710678118654757 0 0 0.70710678118654757"
                            type="box" size="0.0125 0.045 0.0125" rgba="0.3 0.3 0.35 1" group="1"/>
                      <camera name="depth_camera" pos="0.066 -0.0175 0.035" quat="0 0.70710678118654757 0.70710678118654757 0"
                              fovy="42.6"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <geom class="dark" type="box" pos="0 0.014 0.027" size="0.011 0.012 0.027"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <geom class="dark" type="box" pos="0 0.014 0.027" size="0.011 0.012 0.027"/>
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

  <keyframe>
    <key name="home" qpos="0 -0.78539816339744828 0 -2.3561944901923448 0 1.5707963267948966 0.78539816339744828"/>
  </keyframe>
</mujoco>
