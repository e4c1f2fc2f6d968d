# /redpar/platform_state  sensor_msgs/msg/JointState  (ground truth of the plant simulator)
#   ros2 topic pub --once /redpar/platform_state sensor_msgs/msg/JointState "$(cat msg_examples/redpar_platform_state.yaml)"
# Platform coordinates, matched by name: position [m, m, rad], velocity [m/s, m/s, rad/s].
header:
  stamp: {sec: 1, nanosec: 0}
  frame_id: ''
name: [x_E, y_E, psi]
position: [-0.075023678716, 0.025950657873, 0.079862782739]
velocity: [-0.123574561302, -0.157255612934, -0.010175077673]
effort: []
