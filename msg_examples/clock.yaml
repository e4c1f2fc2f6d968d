# /clock  rosgraph_msgs/msg/Clock  (published by plant_simulator in lockstep mode: sim time k * dt)
#   ros2 topic pub --once /clock rosgraph_msgs/msg/Clock "$(cat msg_examples/clock.yaml)"
clock: {sec: 1, nanosec: 0}
