# Parameters of the plant_simulator node (ROS 2 params file).
#   ros2 run redpar_ros plant_simulator --ros-args --params-file config/plant_simulator.yaml
# All read-only except command_timeout.
/**:
  ros__parameters:
    mode: realtime               # realtime (own timer, zero-order hold) | lockstep (publishes /clock)
    rate_hz: 1000.0              # [Hz]
    command_timeout: 0.01        # [s] no valid command for this long: zero torque (10 periods)
    noise_std_m: 0.0             # [m] encoder noise at the arm tips
    payload_fraction: 0.0        # extra payload / platform mass and inertia (0.2 = +20 %)
    joint_friction: 0.0          # [N m s/rad] viscous drive friction
    backlash: 0.0                # [rad] gear backlash of each drive
    seed: 0                      # noise seed
    duration: 0.0                # [s] of simulated time, then the node exits (0: forever)
    lockstep_retry: 0.05         # [s] lockstep: re-publish the state when no answer came
    wait_for_subscribers: 0      # lockstep: first state once /redpar/joint_states has this many readers
    # trajectory_file: /path/to/trajectory.yaml   # default: the package's config/trajectory.yaml
    # initial_pose: [0.07, 0.042, 0.0]           # [m, m, rad]; default: the trajectory's start
