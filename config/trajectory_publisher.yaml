# Parameters of the trajectory_publisher node (ROS 2 params file).
#   ros2 run redpar_ros trajectory_publisher --ros-args --params-file config/trajectory_publisher.yaml
/**:
  ros__parameters:
    rate_hz: 1000.0              # [Hz] (read-only)
    preview: 10                  # samples after the current one (>= the GPC horizon)
    publish_every: 5             # real time: every 5th sample, preview + 6 samples (read-only)
    loop: false                  # repeat: forward, then backward, and again
    start_delay: 1.0             # [s] at rest before the motion (sim time in lockstep; read-only)
    # trajectory_file: /path/to/trajectory.yaml   # default: the package's config/trajectory.yaml
