# /redpar/joint_states  sensor_msgs/msg/JointState
#   ros2 topic pub --once /redpar/joint_states sensor_msgs/msg/JointState "$(cat msg_examples/redpar_joint_states.yaml)"
# The four drives, matched by name (any order): position [rad], velocity [rad/s],
# effort = torque applied over the last period [N m]. (The pose of t = 1.0 s of the trajectory.)
header:
  stamp: {sec: 1, nanosec: 0}
  frame_id: ''
name: [drive_1, drive_2, drive_3, drive_4]
position: [1.728275411574, 2.981833181537, -1.838570613792, 0.007548526759]
velocity: [0.405944803432, 0.375566361815, -0.362477429215, -0.513436658344]
effort: [-0.717412405161, 0.777599511518, 0.711000319666, -0.508456068036]
