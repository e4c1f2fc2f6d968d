# The reference robot of redpar_ros (see README, "The reference robot").
# 4-RRR planar parallel robot: four drives at the corners of a square frame,
# four proximal and four distal arms, one platform with 3 DOF (x_E, y_E, psi).
# SI units throughout: m, rad, kg, kg*m^2, N*m, s.
name: reference_4rrr
drive_names: [drive_1, drive_2, drive_3, drive_4]
coordinate_names: [x_E, y_E, psi]
geometry:
  # Drive axes A_i in the frame [m].
  drive_axes: [[-0.40, -0.40], [0.40, -0.40], [0.40, 0.40], [-0.40, 0.40]]
  # Platform joints c_i = radius * (cos b_i, sin b_i) in the platform frame.
  platform_joint_radius: 0.05          # [m]
  platform_joint_angles_deg: [225.0, 315.0, 45.0, 135.0]
  proximal_length: 0.35                # l1 [m]
  distal_length: 0.35                  # l2 [m]
  # Assembly mode: q_i = atan2(d_i) + mode_i * arccos(...), mode_i = +1 for all legs.
  assembly_mode: [1, 1, 1, 1]
inertia:
  proximal_mass: 1.2                   # [kg], uniform bar, CoM at mid-length
  proximal_inertia: 0.01225            # [kg m^2] about its CoM = 1.2 * 0.35^2 / 12
  distal_mass: 0.8                     # [kg]
  distal_inertia: 0.008166666666666666 # [kg m^2] = 0.8 * 0.35^2 / 12
  platform_mass: 3.0                   # [kg], CoM at E
  platform_inertia: 0.02               # [kg m^2]
  rotor_inertia: 0.005                 # [kg m^2] rotor + gearbox reflected to the drive axis
torque_limit: 20.0                     # |u_i| <= torque_limit [N m]
gravity: [0.0, 0.0]                    # in-plane gravity [m/s^2]; (0, -9.81) for a vertical robot
home_pose: [0.0, 0.0, 0.0]             # [m, m, rad]
working_region:
  max_radius: 0.10                     # |E| <= 0.10 m
  max_abs_psi: 0.20                    # |psi| <= 0.20 rad
sampling_period: 0.001                 # [s]
# The paper's Tab. 1 settings.
controllers:
  gpc: {lambda_: 1.0e-10, horizon: 10}
  idc: {kp: 18000.0, kd: 400.0}
  smc: {P: 8.0, eta: 1.25, jury: [110.0, 10.0]}
