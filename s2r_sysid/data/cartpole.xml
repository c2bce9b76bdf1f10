<!--
  s2r-sysid cart-pole: the MuJoCo realisation of the project's one model.

  Units are SI throughout: m, kg, s, N, rad. Conventions (shared with the analytic model
  and the log contract s2r-log/1):
    x      cart position, 0 at track centre, positive where u > 0 pushes the cart;
    theta  pole angle, 0 upright, positive when the tip leans toward +x, +-pi hanging.

  Every element is named (tests/test_model.py checks it). The values below are the
  nominal parameter set (s2r_sysid/params.py); s2r_sysid.sim.mujoco_model writes any
  other ParameterSet into this file through mujoco.MjSpec, and stores every canonical
  parameter as a custom numeric "s2r_<name>" so a written model is self-describing.
-->
<mujoco model="s2r_cartpole">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <!-- timestep s; RK4: every force (the pole's centripetal coupling m l sin(theta) theta_dot^2
       included) at each stage's own state, so the effects below are their continuous laws.
       Semi-implicit Euler is first order in that velocity-dependent force: at 2 ms it cost
       0.3 mm RMS on fast swings (issue 22, docs/effects.md); a model written at
       integrator="Euler" is still realised for it (s2r_sysid.sim.mujoco_model). No geom
       collides, so contacts are off; the only constraints are the dry friction (two pieces)
       and the travel limit, which PGS solves exactly in a few sweeps (no warm start needed). -->
  <option timestep="0.002" gravity="0 0 -9.81" integrator="RK4" solver="PGS" iterations="4" ls_iterations="4">
    <flag contact="disable" warmstart="disable"/>
  </option>
  <size memory="1M"/>

  <visual>
    <!-- offscreen buffer for OSMesa/EGL video renders, px -->
    <global offwidth="1280" offheight="720"/>
    <!-- no shadow map: software rendering (OSMesa) costs about 5x more with shadows -->
    <quality shadowsize="0"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5"/>
  </visual>

  <custom>
    <!-- canonical parameters (SI units, see s2r_sysid/params.py); read back by load_params -->
    <numeric name="s2r_mass_cart" data="0.5"/>        <!-- kg -->
    <numeric name="s2r_mass_pole" data="0.1"/>        <!-- kg -->
    <numeric name="s2r_pole_length" data="0.5"/>      <!-- m, full rod length -->
    <numeric name="s2r_force_max" data="5"/>          <!-- N at |u_eff| = 1 -->
    <numeric name="s2r_cart_viscous" data="0.5"/>     <!-- N s/m -->
    <numeric name="s2r_cart_coulomb" data="0.2"/>     <!-- N -->
    <numeric name="s2r_pivot_damping" data="0.001"/>  <!-- N m s/rad -->
    <numeric name="s2r_latency" data="0.02"/>         <!-- s, command dead time -->
    <numeric name="s2r_deadband" data="0.05"/>        <!-- dimensionless, of |u| -->
    <numeric name="s2r_motor_tau" data="0.03"/>       <!-- s, first-order motor lag -->
    <numeric name="s2r_gyro_bias" data="0"/>          <!-- rad/s, integrated-gyro drift -->
    <numeric name="s2r_pole_com_ratio" data="1"/>     <!-- com distance / (L/2); 1: uniform rod -->
    <numeric name="s2r_pole_gyration_ratio" data="1"/> <!-- I_com / (m L^2/12); 1: uniform rod -->
    <numeric name="s2r_theta_offset" data="0"/>       <!-- rad, angle-sensor zero offset -->
    <numeric name="s2r_motor_asymmetry" data="0"/>    <!-- gain force_max (1 + a sign u) -->
    <numeric name="s2r_back_emf" data="0"/>           <!-- s/m, 1/v_max (no-load speed) -->
    <numeric name="s2r_angle_bow" data="0"/>          <!-- 1, theta_meas = theta + angle_bow sin(theta) -->
    <numeric name="s2r_track_half_length" data="0.3"/> <!-- m, cart centre travel each way -->
  </custom>

  <asset>
    <texture name="tex_grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.15 0.2" width="256" height="256"/>
    <material name="mat_floor" texture="tex_grid" texrepeat="8 8" reflectance="0"/>
    <material name="mat_rail" rgba="0.6 0.6 0.65 1"/>
    <material name="mat_cart" rgba="0.85 0.45 0.1 1"/>
    <material name="mat_pole" rgba="0.2 0.6 0.9 1"/>
    <material name="mat_stop" rgba="0.7 0.1 0.1 1"/>
    <material name="mat_sensor" rgba="0.1 0.9 0.2 1"/>
  </asset>

  <worldbody>
    <light name="light_top" pos="0 -1 2.5" dir="0 0.3 -1" directional="true"/>
    <camera name="cam_front" pos="0 -2.2 0.45" xyaxes="1 0 0 0 0.2 1" fovy="45"/>
    <camera name="cam_track" mode="trackcom" pos="0 -1.6 0.4" xyaxes="1 0 0 0 0.2 1"/>
    <!-- visual only: no geom collides (contype/conaffinity 0); the track limit is the slide range -->
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.12" material="mat_floor" contype="0" conaffinity="0"/>
    <geom name="rail" type="box" size="0.42 0.01 0.01" pos="0 0 -0.035" material="mat_rail" contype="0" conaffinity="0"/>
    <!-- end stops the two ultrasonic rangefinders see; half thickness 0.01 m.
         Their inner faces stand 0.06 m beyond the travel limit (cart half width 0.05 m). -->
    <geom name="stop_neg" type="box" size="0.01 0.06 0.06" pos="-0.37 0 0" material="mat_stop" contype="0" conaffinity="0"/>
    <geom name="stop_pos" type="box" size="0.01 0.06 0.06" pos="0.37 0 0" material="mat_stop" contype="0" conaffinity="0"/>

    <body name="cart" pos="0 0 0">
      <!-- x: m; range: track limits m. damping: half of cart_viscous N s/m, the other half on
           the tendon slider_passive (the two halves matter for an Euler model: implicit and
           explicit, together the midpoint; RK4 takes both at each stage). frictionloss: the
           first of two clipped-linear pieces of the regularised dry friction
           cart_coulomb * tanh(v / 0.01) N, the second on slider_passive; solref/solimpfriction
           set the piece's slope, impedance at its floor: the clipped-linear law itself
           (s2r_sysid.sim.mujoco_model._write_cart_coulomb). -->
      <joint name="slider" type="slide" axis="1 0 0" range="-0.3 0.3" limited="true"
             damping="0.25" frictionloss="0.106499" solreffriction="-1 -24.8035"
             solimpfriction="0.0001 0.0001 0.001 0.5 2" solreflimit="0.005 1"/>
      <!-- mass_cart kg (the pole's hinge adds no mass) -->
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="cart_body" type="box" size="0.05 0.04 0.025" material="mat_cart" contype="0" conaffinity="0"/>
      <!-- ultrasonic rangefinders: site z axes point along -x and +x, toward the end stops -->
      <site name="sonar_neg" pos="-0.05 0 0" zaxis="-1 0 0" size="0.006" material="mat_sensor"/>
      <site name="sonar_pos" pos="0.05 0 0" zaxis="1 0 0" size="0.006" material="mat_sensor"/>

      <body name="pole" pos="0 0 0">
        <!-- theta: rad, 0 upright, + toward +x; damping: half of pivot_damping N m s/rad
             (the other half on the tendon hinge_passive, as for the slider) -->
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.0005"/>
        <!-- the pole's inertial: mass_pole kg, full length pole_length m, pivoted at one end.
             Uniform rod (effect pole_inertia off): centre of mass at L/2, inertia m L^2/12
             about it (kg m^2); pole_inertia moves the centre of mass to
             pole_com_ratio L/2 and scales the inertia by pole_gyration_ratio -->
        <inertial pos="0 0 0.25" mass="0.1" diaginertia="0.00208333 0.00208333 1e-6"/>
        <geom name="pole_rod" type="capsule" fromto="0 0 0 0 0 0.5" size="0.01" material="mat_pole" contype="0" conaffinity="0"/>
        <!-- IMU on the pole, 0.05 m above the pivot -->
        <site name="imu" pos="0 0 0.05" size="0.008" material="mat_sensor"/>
        <site name="pole_tip" pos="0 0 0.5" size="0.005" material="mat_sensor"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- passive tendons of coefficient 1 on each joint: MuJoCo's Euler step treats tendon
         damping explicitly (velocity half a step early in the leapfrog reading) and joint
         damping implicitly (half a step late), so an Euler model halves each damping
         between them (second order); under RK4 the split changes nothing.
         slider_passive also carries the second dry-friction piece. -->
    <fixed name="slider_passive" damping="0.25" frictionloss="0.093501" solreffriction="-1 -9.00452"
           solimpfriction="0.0001 0.0001 0.001 0.5 2">
      <joint joint="slider" coef="1"/>
    </fixed>
    <fixed name="hinge_passive" damping="0.0005">
      <joint joint="hinge" coef="1"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- DC motor and driver: normalised command u in [-1, 1] (ctrlrange 1.5: room for the
         stronger direction of motor_asymmetry); force N = force_max * act; back_emf adds
         biastype="affine" (biasprm[2] = force_max back_emf), forcerange and as much slider
         damping: the force is clipped to the drive's speed-dependent limit;
         continuous first-order filter dact/dt = (ctrl - act)/dynprm[0], dynprm = motor_tau
         (integrated by RK4 with the state); delay s: native MuJoCo dead time, linear
         interpolation of the ctrl history (one ctrl per step, the command's mean over it),
         delay = latency + timestep/2 puts the interpolated ramp's centre on the command edge
         (s2r_sysid.sim.mujoco_model.actuator_timing_continuous): for the nominal latency
         0.02 s, delay = 0.021 s. -->
    <general name="motor" joint="slider" ctrlrange="-1.5 1.5" ctrllimited="true"
             gainprm="5" biastype="none" dyntype="filter" dynprm="0.03" actearly="false"
             delay="0.021" nsample="14" interp="linear"/>
  </actuator>

  <sensor>
    <!-- joint encoders: m, rad, m/s, rad/s -->
    <jointpos name="cart_x" joint="slider"/>
    <jointpos name="pole_theta" joint="hinge"/>
    <jointvel name="cart_x_dot" joint="slider"/>
    <jointvel name="pole_theta_dot" joint="hinge"/>
    <!-- IMU: rad/s, m/s^2 (site frame) -->
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <!-- ultrasonic distances to the end stops, m -->
    <rangefinder name="range_neg" site="sonar_neg"/>
    <rangefinder name="range_pos" site="sonar_pos"/>
    <!-- motor force on the cart, N -->
    <actuatorfrc name="motor_force" actuator="motor"/>
  </sensor>
</mujoco>
