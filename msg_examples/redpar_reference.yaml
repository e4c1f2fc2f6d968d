# /redpar/reference  trajectory_msgs/msg/JointTrajectory
#   ros2 topic pub --once /redpar/reference trajectory_msgs/msg/JointTrajectory "$(cat msg_examples/redpar_reference.yaml)"
# points[0] is the current sample (t = 1.0 s of config/trajectory.yaml), points[1:] the preview,
# time_from_start = i * dt (dt = 1 ms, the controller's period); header.stamp = time of points[0].
# joint_names are matched by name (any order). SI units: m, m, rad and their derivatives.
header:
  stamp: {sec: 1, nanosec: 0}
  frame_id: ''
joint_names: [x_E, y_E, psi]
points:
  - positions: [-0.075023678716, 0.025950657873, 0.079862782739]
    velocities: [-0.123574561302, -0.157255612934, -0.010175077673]
    accelerations: [0.748836252065, -0.588450291912, -0.376932677169]
    effort: []
    time_from_start: {sec: 0, nanosec: 0}
  - positions: [-0.075146878393, 0.02579310863, 0.079852419203]
    velocities: [-0.12282432681, -0.157842278061, -0.010551986042]
    accelerations: [0.751629895531, -0.584877746715, -0.37688376383]
    effort: []
    time_from_start: {sec: 0, nanosec: 1000000}
  - positions: [-0.075269326441, 0.02563497451, 0.079841678783]
    velocities: [-0.122071307192, -0.158425364006, -0.010928844608]
    accelerations: [0.754406495267, -0.581291939009, -0.376833071694]
    effort: []
    time_from_start: {sec: 0, nanosec: 2000000}
