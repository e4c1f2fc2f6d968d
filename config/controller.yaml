# Parameters of the controller node (ROS 2 params file).
#   ros2 run redpar_ros controller --ros-args --params-file config/controller.yaml
# Change at run time with e.g.  ros2 param set /controller strategy smc
# (read-only: rate_hz, state_source). Ranges: ros2 param describe /controller <name>.
/**:
  ros__parameters:
    rate_hz: 1000.0              # [Hz], the law's period is 1/rate_hz (read-only)
    state_source: encoders       # encoders (estimated from the 4 drives) | ground_truth (read-only)
    feedback_timeout: 0.01       # [s] older feedback is stale: stop commanding (real time)
    strategy: idc                # gpc | idc | smc
    takeover_time: 1.0           # [s] a (re)start off the reference blends onto it, at most this long (0: at once)
    gap_fallback: true           # a state after skipped periods (or one the law would answer
                                 # late): IDC, gains scaled to the gap (real time)
    redundancy: min_energy       # min_energy | anti_backlash
    preload: 1.0                 # [N m] least |torque| of every drive in anti_backlash
    preload_pattern: null_space  # null_space | opposite: anti-backlash sign pattern
    # Gains (defaults: config/robot.yaml, the paper's Tab. 1).
    idc:
      kp: [18000.0, 18000.0, 18000.0]   # diagonal of K_P [1/s^2]; a single number sets all
      kd: [400.0, 400.0, 400.0]         # diagonal of K_D [1/s]
      feedforward: zoh                  # sample | zoh
    smc:
      P: 8.0                            # damping of the reaching law [1/s]
      eta: 1.25                         # gain coefficient of K
      jury: [110.0, 10.0]               # C^i = [c_1, c_2] of s = C e
      psi_filter: 0.5                   # smoothing of the perturbation estimate
    gpc:
      lambda: 1.0e-10                   # input penalisation [m^2/(N m)^2]
      horizon: 10                       # prediction horizon [samples] (<= the reference preview)
      qp_time_limit: 0.00025            # real time only: OSQP's budget per QP [s] (0: none)
