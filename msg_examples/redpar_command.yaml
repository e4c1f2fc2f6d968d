# /redpar/command  sensor_msgs/msg/JointState
#   ros2 topic pub --once /redpar/command sensor_msgs/msg/JointState "$(cat msg_examples/redpar_command.yaml)"
# Drive torques in effort [N m], matched by name (any order); position and velocity stay empty.
# header.stamp = the stamp of the /redpar/joint_states message this command answers.
header:
  stamp: {sec: 1, nanosec: 0}
  frame_id: ''
name: [drive_1, drive_2, drive_3, drive_4]
position: []
velocity: []
effort: [-0.717412405161, 0.777599511518, 0.711000319666, -0.508456068036]
