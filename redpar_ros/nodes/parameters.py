"""
The parameters of the nodes, declared in one place (name, default, description, options).

Each table row is ``(name, default, description, options)`` with the options of
:func:`redpar_ros.nodes.common.descriptor`: ``lo``/``hi`` (a range the
ParameterDescriptor carries and rclpy enforces), ``integer``, ``choices``
(listed in ``additional_constraints``; the node checks them) and
``read_only`` for what cannot change while a node runs (rates, the plant's
mode and physics). The controller also declares every strategy's gains from
the controllers' ``PARAMS`` (:func:`redpar_ros.nodes.common.strategy_parameters`)
and the parameters all strategies share (``COMMON_PARAMS``). docs/nodes.md
lists them; ``test/test_launch.py`` checks that the params files set only
declared parameters.
"""

from rclpy.parameter import Parameter
from redpar_ros import config_path
from redpar_ros.controllers import CONTROLLERS
from redpar_ros.loop import TAKEOVER_SPEC

__all__ = ['MODES', 'SOURCES', 'PLANT', 'CONTROLLER', 'TRAJECTORY', 'TABLES']

MODES = ('realtime', 'lockstep')
SOURCES = ('encoders', 'ground_truth')
_RO = {'read_only': True}
_RATE = ('rate_hz', 1000.0, 'rate [Hz]; the period dt = 1/rate_hz of the loop',
         dict(lo=1.0, hi=10000.0, **_RO))
_TRAJECTORY_FILE = ('trajectory_file', str(config_path('trajectory.yaml')),
                    'trajectory YAML (lines and arcs, see redpar_ros.trajectory)', _RO)

PLANT = (
    ('mode', 'realtime', 'realtime: own timer, zero-order hold of the latest command; '
     'lockstep: one step per answer, publishes /clock', dict(choices=MODES, **_RO)),
    _RATE,
    ('command_timeout', 0.01, 'no valid command for this long [s]: zero torque (default 10 '
     'periods at 1 kHz)', {'lo': 1e-4, 'hi': 60.0}),
    ('noise_std_m', 0.0, 'encoder noise std at the arm tips [m]', dict(lo=0.0, hi=0.01, **_RO)),
    ('payload_fraction', 0.0, "extra payload / the platform's mass and inertia (0.2: +20 %)",
     dict(lo=0.0, hi=10.0, **_RO)),
    ('joint_friction', 0.0, 'viscous drive friction [N m s/rad]', dict(lo=0.0, hi=100.0, **_RO)),
    ('backlash', 0.0, 'gear backlash of each drive [rad] (0: none)', dict(lo=0.0, hi=0.1, **_RO)),
    ('seed', 0, 'noise seed', dict(lo=0, hi=2**31 - 1, integer=True, **_RO)),
    _TRAJECTORY_FILE,
    ('initial_pose', Parameter.Type.DOUBLE_ARRAY, '[x_E, y_E, psi] at the start [m, m, rad] '
     "(unset: the trajectory's start)", _RO),
    ('duration', 0.0, 'simulated time after which the plant stops and the node exits [s] '
     '(0: run until stopped)', dict(lo=0.0, hi=1e6, **_RO)),
    ('lockstep_retry', 0.05, 'lockstep: re-publish the state (and /clock) when no answer came '
     'within this [s]', dict(lo=1e-3, hi=10.0, **_RO)),
    ('wait_for_subscribers', 0, 'take step 0 (publish the first state) only once '
     '/redpar/joint_states has this many subscriptions and their readers have matched (2: '
     'the controller and a recorder, so that a recording starts at step 0; real time, '
     'composed with in-process delivery: 1, the recorder)',
     dict(lo=0, hi=100, integer=True, **_RO)),
)

CONTROLLER = (
    _RATE,
    ('state_source', 'encoders', 'encoders: estimated from the 4 drives (least-squares forward '
     "kinematics); ground_truth: the plant's /redpar/platform_state",
     dict(choices=SOURCES, **_RO)),
    ('feedback_timeout', 0.01, 'real time: feedback older than this [s] is stale, the '
     'controller stops commanding (and restarts the law when it is fresh again)',
     {'lo': 1e-4, 'hi': 10.0}),
    ('strategy', 'idc', 'control law, switched at the next cycle (bumpless)',
     {'choices': tuple(sorted(CONTROLLERS))}),
    ('takeover_time', TAKEOVER_SPEC.default, 'a law started (or restarted after stale '
     'feedback) with the robot off the reference (1e-4 m or rad, 1e-2 m/s or rad/s) tracks '
     'a smooth blend from the state it finds onto the reference, joining it after at most '
     'this [s] (sooner for a small error: within 0.8 m/s^2 for the pose, 2 m/s^2 for the '
     'velocity); '
     '0: it closes the gap at once, with the torque that takes (applies to the next '
     'take-over)',
     {'lo': TAKEOVER_SPEC.lo, 'hi': TAKEOVER_SPEC.hi}),
    ('gap_fallback', True, 'real time: a state more than 1.5 periods after the last one '
     'answered (periods skipped: the drives held the last torque over them) is answered by '
     'IDC with its gains scaled to the gap, and the active law resumes bumpless at the next '
     "period; false: the active law answers every state (GPC's and SMC's one-period models "
     'then span the gap)', {}),
    ('wait_for_subscribers', 0, 'real time: answer the first state only once '
     '/redpar/command has this many subscriptions and their readers have matched (2: the '
     'plant and a recorder, so that a recording has the commands from the first)',
     dict(lo=0, hi=100, integer=True, **_RO)),
)

TRAJECTORY = (
    _TRAJECTORY_FILE,
    _RATE,
    ('preview', 10, 'samples after the current one in each message (>= the GPC horizon)',
     {'lo': 0, 'hi': 1000, 'integer': True}),
    ('publish_every', 1, 'real time: publish every n-th sample only (a timer every n '
     'periods); each message then carries preview + n + 1 samples after its current one, so '
     'the newest covers the preview after every sample until the next, with two to spare '
     '(lockstep: 1)',
     dict(lo=1, hi=100, integer=True, **_RO)),
    ('loop', False, 'repeat: forward, then backward (time reversed), and again', {}),
    ('start_delay', 1.0, 'rest at the start pose before the motion [s] (sim time in lockstep)',
     dict(lo=0.0, hi=3600.0, **_RO)),
    ('wait_for_subscribers', 0, 'real time: start the time line (the first message; the '
     'motion start_delay after it) only once /redpar/reference has this many subscriptions '
     'and their readers have matched (2: the controller and a recorder)',
     dict(lo=0, hi=100, integer=True, **_RO)),
    ('wait_for_controller', '', 'real time: hold the motion at the start pose until the '
     'controller of this node name answers (its /diagnostics status counts cycles), and '
     'start it start_delay after that; empty: no wait', _RO),
)

TABLES = {'plant_simulator': PLANT, 'controller': CONTROLLER,
          'trajectory_publisher': TRAJECTORY}
"""The table of each node, by node name."""
