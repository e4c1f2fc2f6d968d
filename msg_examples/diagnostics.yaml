# /diagnostics  diagnostic_msgs/msg/DiagnosticArray  (what each node publishes at 2 Hz)
#   ros2 topic pub --once /diagnostics diagnostic_msgs/msg/DiagnosticArray "$(cat msg_examples/diagnostics.yaml)"
# level is a byte: [0] OK, [1] WARN, [2] ERROR, [3] STALE (a list, so that it becomes one byte).
header:
  stamp: {sec: 1, nanosec: 0}
  frame_id: ''
status:
  - level: [0]
    name: redpar/controller
    message: ok
    hardware_id: redpar
    values:
      - {key: strategy, value: idc}
      - {key: 'rate achieved [Hz]', value: '1000'}
      - {key: 'compute median [ms]', value: '0.21'}
      - {key: rejected total, value: '0'}
