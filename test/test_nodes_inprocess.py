"""
Nodes in this process, called directly: callbacks that raise, and the controller's prepared cycles.

Callbacks that raise are caught, counted, logged, reported as ERROR, and called
again: rclpy's EventsExecutor (what the nodes spin) logs an exception that escapes a
callback and then never calls that subscription's callback again: the node
runs on, its diagnostics look alive, and it is deaf. The nodes' loop callbacks
and timers go through ``common.CallbackErrors.guard``, so that an unexpected
error is loud (diagnostics ERROR, a throttled log line) and the next message
or tick is handled again.
"""

import time

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from redpar_ros.domains import claim_domain
from redpar_ros.loop import ControlLoop, reference_window
from redpar_ros.model import RobotModel
from redpar_ros.nodes.common import (
    CallbackErrors,
    DRIVE_NAMES,
    drive_ticks,
    DrivenTick,
    ERROR,
    joint_state,
    loop_publisher,
    loop_subscription,
    make_executor,
    ReadersGate,
    reference_msg,
    spin,
)
from redpar_ros.plant import Plant
from redpar_ros.trajectory import Trajectory
from sensor_msgs.msg import JointState
from test_nodes_harness import rclpy_context

DOMAIN_ID = claim_domain(85, ids=range(80, 90))  # held for the life of this process


class _Logger:
    def __init__(self):
        self.lines = []

    def error(self, text):
        self.lines.append(text)


class _Node:
    def __init__(self):
        self.logger = _Logger()

    def get_logger(self):
        return self.logger


def test_guard_counts_logs_and_goes_on():
    node = _Node()
    errors = CallbackErrors(node)
    calls = []

    def callback(x):
        calls.append(x)
        if x % 2:
            raise ValueError(f'odd {x}')
        return x

    guarded = errors.guard('/t', callback)
    assert [guarded(x) for x in range(6)] == [0, None, 2, None, 4, None]
    assert calls == list(range(6)) and errors.count == 3
    assert errors.last == '/t: ValueError: odd 5'
    assert len(node.logger.lines) == 1 and 'odd 1' in node.logger.lines[0]  # throttled
    level, text = errors.status()
    assert level == ERROR and '3 callback errors' in text and 'odd 5' in text
    assert errors.status() is None  # reported once; the count stays in the values
    assert errors.values() == {'callback errors': 3,
                               'last callback error': '/t: ValueError: odd 5'}
    with pytest.raises(KeyboardInterrupt):  # not an error of the callback: passes
        errors.guard('/t', lambda: (_ for _ in ()).throw(KeyboardInterrupt()))()


def test_driven_tick_calls_at_its_grid_times_and_skips_missed_periods():
    calls = []
    tick = DrivenTick(0.001, calls.append, start=10.0)
    assert not tick.fire(9.9995) and calls == []              # not due yet
    assert tick.fire(10.0002) and calls == [10.0]             # due: the grid time, not now
    assert tick.due == pytest.approx(10.001)
    assert tick.fire(10.0035)                                 # 2.5 periods late: the latest
    assert calls[-1] == pytest.approx(10.003)                 # grid time passed, once
    assert tick.due == pytest.approx(10.004) and len(calls) == 2
    with pytest.raises(ValueError, match='period'):
        DrivenTick(0.0, calls.append)


@pytest.fixture(scope='module')
def ctx():
    with rclpy_context(DOMAIN_ID) as context:
        yield context


def test_events_executor_keeps_calling_a_guarded_subscription(ctx):
    node = rclpy.create_node('guard_probe', context=ctx)
    errors = CallbackErrors(node)
    got = []

    def callback(msg):
        got.append(msg.header.stamp.nanosec)
        if len(got) == 1:
            raise RuntimeError('the first message fails')

    loop_subscription(node, JointState, '/guard_test', callback, errors=errors)
    pub = loop_publisher(node, JointState, '/guard_test')
    ex = make_executor(ctx)
    ex.add_node(node)
    try:
        end = time.monotonic() + 10.0
        n = 0
        while len(got) < 3 and time.monotonic() < end:
            n += 1
            pub.publish(joint_state(n, DRIVE_NAMES, effort=[0.0] * 4))
            ex.spin_once(timeout_sec=0.05)
        assert len(got) >= 3, f'delivered {got}: the subscription went deaf'
        assert errors.count == 1 and 'the first message fails' in errors.last
    finally:
        ex.shutdown()
        node.destroy_node()


def test_the_nodes_report_an_error_in_their_loop_callbacks(ctx):
    from redpar_ros.nodes.controller import ControllerNode
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    ctrl = ControllerNode(context=ctx)
    plant = PlantSimulator(context=ctx)
    reports = []
    ctrl.diagnose = lambda level, text, values: reports.append((level, text, values))
    try:
        def boom(*_a, **_k):
            raise RuntimeError('injected')
        # the controller's feedback callback: an unexpected error inside
        ctrl.loop.note_feedback = boom
        now = ctrl.get_clock().now().nanoseconds
        raw = serialize_message(joint_state(now, DRIVE_NAMES, position=[0.0] * 4,
                                            velocity=[0.0] * 4, effort=[0.0] * 4))
        ctrl.feedback_sub.callback(raw)   # raises into the executor without the guard
        ctrl.feedback_sub.callback(raw)
        assert ctrl.errors.count == 2 and 'RuntimeError: injected' in ctrl.errors.last
        ctrl._publish_diagnostics()
        level, text, values = reports[-1]
        assert level == ERROR and 'callback errors' in text, (level, text)
        assert values['callback errors'] == 2
        # the plant's tick
        plant.loop.tick = boom
        plant.timer.callback()
        assert plant.errors.count == 1 and 'injected' in plant.errors.last
    finally:
        ctrl.destroy_node()
        plant.destroy_node()


def _drive_real_time_gpc(ctrl, n, k0=800, ahead=2.0, every=1, queue=None, rest=False,
                         late=None):
    """
    Feed ``ctrl`` n states directly and compare its torques with the offline loop's.

    Feed ``ctrl`` (a real-time ControllerNode, GPC) n states of a plant under its own
    commands and the references, directly; compare each torque with the offline loop's
    full steps. The stamps start ``ahead`` s ahead of the clock (> 0: every command
    in time; < 0: every command after its deadline) and advance ``every`` periods (2:
    a period skipped each time, so no cycle was prepared for its state; the plant
    holds the torque meanwhile). References: put into the controller's reference
    input, or with ``queue`` (a list) appended there for its ``ref_input`` to take.
    ``rest``: the robot starts at rest at the trajectory's start instead of on the
    reference (a take-over; the offline loop's time axis is the stamps'). The offline
    loop has the node's ``gap_fallback`` and is told ``late`` (default: ``ahead`` < 0,
    the node's finding).
    Returns the largest difference [N m].
    """
    model = RobotModel.default()
    dt = model.dt_default
    dt_ns = round(dt * 1e9)
    traj = Trajectory.default(dt=dt)
    start = traj.window(k0, 0)            # from sample 800 on: moving
    offline = ControlLoop(model, dt, 'gpc', initial_pose=start.y[0],
                          gap_fallback=ctrl.loop.gap_fallback)
    plant = Plant(model, dt=dt)
    if rest:
        plant.reset(traj.initial_pose)
    else:
        plant.reset(start.y[0], start.ydot[0])
    base = time.time_ns() + round(ahead * 1e9)
    applied, worst = np.zeros(4), 0.0
    for i in range(n):
        k, stamp = k0 + every * i, base + every * i * dt_ns
        raw = serialize_message(reference_msg(stamp, reference_window(traj, k, 20), dt))
        if queue is None or i == 0:
            ctrl.ref.put(raw)
        else:
            queue.append(raw)
        q, qd = plant.encoders()
        ctrl._on_feedback(serialize_message(joint_state(
            stamp, DRIVE_NAMES, position=q, velocity=qd, effort=applied)))
        u = ctrl.loop.last_u
        X = offline.estimate(q, qd)
        u_off = offline.step(X, traj.window(k, 10), u_applied=applied if i else None,
                             t=every * i * dt, late=ahead < 0 if late is None else late)
        worst = max(worst, float(np.abs(u - u_off).max()))
        for _ in range(every):
            applied = plant.step(u).applied
    return worst


def _gpc_controller(ctx, gap_fallback=True):
    from redpar_ros.nodes.controller import ControllerNode
    return ControllerNode(context=ctx, parameter_overrides=[
        Parameter('strategy', value='gpc'), Parameter('feedback_timeout', value=5.0),
        Parameter('gap_fallback', value=gap_fallback)])


def test_real_time_controller_prepares_its_next_cycle(ctx):
    """
    Check that the real-time controller prepares its next cycle, with the offline torques.

    The real-time controller node, fed states and references directly: after the
    first cycle GPC's steps take the prepared path, and its torques are the offline
    loop's (full steps) to second order.
    """
    ctrl = _gpc_controller(ctx)
    n = 150
    try:
        worst = _drive_real_time_gpc(ctrl, n)
        assert worst < 1e-6, worst                                   # [N m]
        assert ctrl.loop.cycles == n
        print(f'prepared {ctrl.loop.prepared} of {n} cycles, worst {worst:.2g} N m')
        assert ctrl.loop.prepared >= n - 2, ctrl.loop.prepared
        assert ctrl.prepare_failures == 0 and ctrl.errors.count == 0
    finally:
        ctrl.destroy_node()


@pytest.mark.parametrize('every', [1, 2])
def test_a_real_time_controller_started_off_the_reference_takes_over(ctx, every):
    """
    Check that a real-time controller started off the reference takes over along the blend.

    The node's first state 15 cm off the reference (the robot at rest at the start,
    the reference 1.04 s into the motion): the node takes over along the blend on the
    time axis of its stamps, as the offline loop with the same times does (its
    prepared cycles to second order; with a period skipped at every state, full
    steps), with torques far from the limit, and its diagnostics count the take-over.
    """
    ctrl = _gpc_controller(ctx)
    reports = []
    ctrl.diagnose = lambda level, text, values: reports.append(values)
    n = 200
    try:
        worst = _drive_real_time_gpc(ctrl, n, k0=1040, every=every, rest=True)
        assert worst < 1e-6, worst                                   # [N m]
        assert ctrl.loop.takeovers == 1 and ctrl.loop.takeover is not None
        assert np.abs(ctrl.loop.last_u).max() < 5.0                  # [N m] (limit 20)
        left = 1.0 - (n - 1) * every * 1e-3                           # [s] of the blend
        assert abs(ctrl.loop.takeover.left((ctrl.answered - ctrl.t0_ns) * 1e-9) - left) < 1e-9
        if every == 1:
            assert ctrl.loop.prepared >= n - 2, ctrl.loop.prepared
        # a period skipped at every state: after the first, the gap fallback's (IDC's)
        assert ctrl.loop.fallbacks == (n - 1 if every == 2 else 0)
        ctrl._publish_diagnostics()
        assert reports[-1]['take-overs'] == 1
        assert reports[-1]['gap fallbacks'] == ctrl.loop.fallbacks
        assert reports[-1]['longest feedback gap [ms]'] == pytest.approx(every * 1.0)
        assert abs(reports[-1]['take-over left [s]'] - left) < 1e-9
    finally:
        ctrl.destroy_node()


def test_the_takeover_time_is_set_at_run_time_and_checked(ctx):
    """
    Check that ``takeover_time`` is set at run time and checked.

    ``ros2 param set /controller takeover_time``: a value in [0, 60] s applies to the
    next take-over; one outside is refused and changes nothing.
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx)
    try:
        assert ctrl.loop.takeover_time == 1.0
        ok = ctrl.set_parameters([Parameter('takeover_time', value=0.25)])[0]
        assert ok.successful and ctrl.loop.takeover_time == 0.25
        for bad in (-1.0, 61.0, float('nan')):
            res = ctrl.set_parameters([Parameter('takeover_time', value=bad)])[0]
            assert not res.successful, bad
            assert ctrl.loop.takeover_time == 0.25
            assert ctrl.get_parameter('takeover_time').value == 0.25
    finally:
        ctrl.destroy_node()


def test_the_gap_fallback_is_set_at_run_time(ctx):
    """
    Check that ``gap_fallback`` is set at run time; a value of another type is refused.

    ``ros2 param set /controller gap_fallback false``: the active law answers every
    state from the next one; a value of another type is refused and changes nothing.
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx)
    try:
        assert ctrl.loop.gap_fallback is True
        assert ctrl.set_parameters([Parameter('gap_fallback', value=False)])[0].successful
        assert ctrl.loop.gap_fallback is False
        for bad in ('no', 0, 1.0):
            assert not ctrl.set_parameters([Parameter('gap_fallback', value=bad)])[0].successful
            assert ctrl.loop.gap_fallback is False
            assert ctrl.get_parameter('gap_fallback').value is False
    finally:
        ctrl.destroy_node()


def test_the_controller_sends_the_fallback_what_its_law_would_answer_late(ctx):
    """
    Check that the gap fallback answers a state that the law would answer late.

    The deadline: with the law's recent steps taking 0.5 s (its estimate), a state
    stamped 0.2 s ahead of the clock would be answered after its period began: the gap
    fallback answers it. A fallback's cycle decays the estimates (x 0.98), a law's step
    moves its own toward the time it took (EWMA, weight 0.1); a new law starts at none.
    """
    from redpar_ros.loop import LAW_TIME_DECAY, LAW_TIME_GAIN
    ctrl = _gpc_controller(ctx)
    ctrl.law_ns[('gpc', False)] = ctrl.law_ns[('gpc', True)] = 0.5e9
    try:
        # (the first state starts the law whatever the time; after it the fallback's
        # torques came in time, so the law resumed and prepared: its prepared steps'
        # estimate is what keeps it out)
        worst = _drive_real_time_gpc(ctrl, 5, ahead=0.2, late=True)
        assert worst < 1e-9, worst  # (the offline loop told late: its fallback, the same)
        assert ctrl.loop.fallbacks == 4 and ctrl.loop.late_steps == 5
        est = 0.5e9 * LAW_TIME_DECAY ** 4
        assert ctrl.law_ns[('gpc', True)] == pytest.approx(est)
        assert ctrl.law_ns[('gpc', False)] < est * (1 - LAW_TIME_GAIN) * 1.001  # (its step)
        late, key = ctrl._deadline(time.time_ns() + 10**9, None)
        assert not late and key == ('gpc', False)
        ctrl.loop._fallback_info = None  # (as after a step of the law's, prepared, 1 ms)
        ctrl.loop.ctrl.last_info = {'prepared': True}
        ctrl._time_law(key, 1e6)
        key = ('gpc', True)
        assert ctrl.law_ns[key] == pytest.approx(est + LAW_TIME_GAIN * (1e6 - est))
        ctrl.loop.strategy = 'idc'  # (another law: no estimate, never late for it)
        assert ctrl._deadline(time.time_ns() + 10**6, None) == (False, ('idc', False))
    finally:
        ctrl.destroy_node()


def test_a_storm_of_parameter_sets_logs_one_line_a_second(ctx):
    """
    Check that a storm of parameter sets logs at most one line a second.

    100 ``set_parameters`` a second (test_faults' storm): each is staged, and the log
    says so at most once a second, counting the sets it did not print. rclpy's logger
    costs ~0.3-0.7 ms a call in the loop's thread; one line per set cost the storm
    ~3 times the late cycles (docs/realtime.md, Twelfth round).
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx)
    lines, now = [], [100.0]

    class Logger:
        def info(self, text):
            lines.append(text)

    ctrl.log.logger, ctrl.log.clock = Logger(), lambda: now[0]
    try:
        for i in range(100):  # one second's storm: all within the throttle's period
            value = 18000.0 + i
            assert ctrl.set_parameters([Parameter('idc.kp', value=value)])[0].successful
            now[0] += 0.0099
        assert lines == ["staged for the next cycle: {'idc.kp': 18000.0}"]
        assert not ctrl.set_parameters([Parameter('idc.kp', value=-1.0)])[0].successful
        now[0] += 0.02  # past the second: the next set is said, with the count
        assert ctrl.set_parameters([Parameter('idc.kp', value=20000.0)])[0].successful
        assert lines[1:] == ["staged for the next cycle: {'idc.kp': 20000.0} (99 more since "
                             'the last such line: /parameter_events has them all)']
        assert ctrl.get_parameter('idc.kp').value == 20000.0  # the last valid one
        pending = ctrl.loop.pending  # staged for the next cycle (kp per coordinate)
        assert list(pending) == [('idc', 'kp')]
        assert np.all(np.asarray(pending['idc', 'kp']) == 20000.0)
    finally:
        ctrl.destroy_node()


def test_the_real_time_controller_reports_its_first_answer_at_once(ctx):
    """
    Check that the real-time controller reports its first answer at once.

    The first command is followed by a /diagnostics report counting it (what a
    trajectory publisher's wait_for_controller waits for), the later ones are not (the
    report's timer is not spun here).
    """
    ctrl = _gpc_controller(ctx)
    reports = []
    ctrl.diagnose = lambda level, text, values: reports.append(values['cycles'])
    try:
        _drive_real_time_gpc(ctrl, 3)
        assert ctrl.loop.cycles == 3 and reports == [1]
    finally:
        ctrl.destroy_node()


@pytest.mark.parametrize('gap_fallback', [True, False])
def test_after_a_late_command_the_controller_prepares_the_window_not_the_law(ctx, gap_fallback):
    """
    Check that after a late command the controller prepares the window, not the law.

    Every command after its deadline: the law never prepares (its preparation assumes
    the command applied from the next sample on), but the next cycle's reference window
    is still read and re-sampled after the command, off the next cycle's path: after
    the first cycle no cycle re-samples the reference itself. Torques as offline: with
    the gap fallback (default), each late state after the first is the fallback's
    (IDC), as the offline loop told ``late`` answers it; without, GPC's full steps.
    """
    ctrl = _gpc_controller(ctx, gap_fallback)
    on_path = []
    window = ctrl.ref.window

    def counted(stamp, rows, strict=False, count=True):
        on_path.append(count)  # the cycle's own call counts stale answers; _prepare's not
        return window(stamp, rows, strict, count)
    ctrl.ref.window = counted
    n = 60
    try:
        worst = _drive_real_time_gpc(ctrl, n, ahead=-2.0)  # 2 s old: late, not stale (5 s)
        assert worst < 1e-9, worst                                   # full steps [N m]
        assert ctrl.loop.cycles == n and ctrl.loop.prepared == 0
        assert ctrl.loop.late_steps == n
        assert ctrl.loop.fallbacks == (n - 1 if gap_fallback else 0)
        assert on_path.count(True) == 1 and on_path.count(False) == n, on_path[:5]
        assert ctrl.next is not None and ctrl.prepare_failures == 0 and ctrl.errors.count == 0
    finally:
        ctrl.destroy_node()


def test_an_unprepared_cycle_reads_no_new_reference_while_the_old_one_covers(ctx):
    """
    Check that an unprepared cycle reads no new reference while the old one covers.

    States that skip a period (a late tick of the plant): no cycle was prepared
    for its state. The cycle re-samples the message in use, which covers the rows
    needed; the new message (decoding it and building its re-sampler takes ~90 us)
    is read after the command, in the preparation. Torques as offline.
    """
    import inspect
    ctrl = _gpc_controller(ctx)
    queue, takers = [], []

    def take():
        takers.append(inspect.stack()[2].function)  # who called _read_reference
        return queue.pop(0) if queue else None
    ctrl.ref_input.take = take
    n = 40
    try:
        worst = _drive_real_time_gpc(ctrl, n, every=2, queue=queue)
        assert worst < 1e-9, worst                                   # full steps [N m]
        assert ctrl.loop.cycles == n and ctrl.loop.prepared == 0    # none prepared
        # the first cycle has no message in use yet: it reads; after it only the
        # preparations do, one each
        assert takers == ['_window'] + ['_prepare'] * n, takers[:6]
        assert not queue and ctrl.ref.stale == 0 and ctrl.errors.count == 0
    finally:
        ctrl.destroy_node()


def test_the_lockstep_plant_starts_when_its_readers_have_matched_its_writers(ctx):
    """
    Check that the lockstep plant starts once its readers have matched its writers.

    With wait_for_subscribers, the counted subscriptions (the writer's side of the
    matches) are not enough: the /clock of step 0 goes out alone, and the first state
    only once every reliable /clock reader has acknowledged it (the readers' side);
    /clock is not sent twice.
    """
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    plant = PlantSimulator(context=ctx, parameter_overrides=[
        Parameter('mode', value='lockstep'), Parameter('use_sim_time', value=True),
        Parameter('wait_for_subscribers', value=1)])
    sent, acked = [], []
    try:
        for topic, pub in zip(plant.topics, plant.pubs):
            pub.publish = lambda msg, topic=topic: sent.append(topic)
        plant.pubs[0].wait_for_all_acked = lambda timeout: bool(acked)
        plant.state_pub.get_subscription_count = lambda: 0
        plant._send()
        assert sent == []                                  # nobody subscribed yet
        plant.state_pub.get_subscription_count = lambda: 1
        plant._send()
        plant._send()
        assert sent == ['/clock']                          # counted, not acknowledged
        acked.append(True)
        plant._send()
        assert sent == ['/clock', '/redpar/joint_states', '/redpar/platform_state']
        assert plant.gate.open
        plant._send()                                      # a re-send: all three again
        assert sent[3:] == ['/clock', '/redpar/joint_states', '/redpar/platform_state']
    finally:
        plant.destroy_node()


class _Writer:
    """A publisher's surface that ReadersGate uses: counts, publishes, acknowledgements."""

    def __init__(self, topic='/probe'):
        self.topic_name, self.subs, self.sent, self.acked = topic, 0, [], False

    def get_subscription_count(self):
        return self.subs

    def publish(self, msg):
        self.sent.append(msg)

    def wait_for_all_acked(self, timeout):
        assert timeout.nanoseconds == 0  # never blocks the loop
        return self.acked


def test_readers_gate_opens_when_counted_and_acknowledged():
    """
    Check that the readers' gate opens when counted and acknowledged, or after a timeout.

    The count first (no time limit), then the probe goes out (again every repeat s)
    and the gate opens when it is acknowledged, or timeout s after it with a warning.
    """
    node = _Node()
    node.logger.info = node.logger.warning = node.logger.error
    writer, probe = _Writer('/redpar/joint_states'), _Writer('/diagnostics')
    gate = ReadersGate(node, writer, 2, writer.topic_name, probe, lambda: 'probe', repeat=0.05,
                       timeout=1.0)
    assert not gate.ready(0.0) and not gate.ready(100.0) and probe.sent == []  # uncounted
    writer.subs = 2
    assert not gate.ready(100.0) and probe.sent == ['probe']
    assert not gate.ready(100.02) and len(probe.sent) == 1       # not yet repeat s later
    assert not gate.ready(100.06) and len(probe.sent) == 2       # again: a heartbeat
    probe.acked = True
    assert gate.ready(100.07) and gate.open and gate.waited == pytest.approx(100.07)
    assert 'matched: starting' in node.logger.lines[-1]
    assert gate.ready(200.0) and len(probe.sent) == 2            # open: no more probes
    once = ReadersGate(node, writer, 1, '/t', probe, lambda: 'clock')  # repeat=None
    probe.acked, probe.sent = False, []
    assert not once.ready(0.0) and not once.ready(5.0) and probe.sent == ['clock']
    assert once.ready(10.5) and 'not acknowledged' in node.logger.lines[-1]  # timeout
    assert ReadersGate(node, writer, 0, '/t', probe, lambda: 1).ready(0.0)  # nothing to wait
    # counted, probed, then the count drops (a reader re-made): no start by the
    # acknowledgement of the readers left, no more probes, but the timeout still runs
    flap = ReadersGate(node, writer, 2, '/t', probe, lambda: 'flap', repeat=0.05, timeout=1.0)
    writer.subs, probe.acked, probe.sent = 2, False, []
    assert not flap.ready(0.0) and probe.sent == ['flap']
    writer.subs, probe.acked = 1, True
    assert not flap.ready(0.5) and probe.sent == ['flap']
    assert flap.ready(1.1) and 'not acknowledged' in node.logger.lines[-1]


def test_the_real_time_plant_and_trajectory_wait_for_their_readers(ctx):
    """
    Check that the real-time plant and trajectory wait for their readers.

    Real time with wait_for_subscribers: the plant's first tick (step 0, the origin of
    its time line) and the trajectory's first message (its time line, the motion
    start_delay after it) come only once the counted readers have acknowledged the
    /diagnostics probe; until then they publish nothing else and step nothing.
    """
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher
    plant = PlantSimulator(context=ctx, parameter_overrides=[
        Parameter('wait_for_subscribers', value=2)])
    traj = TrajectoryPublisher(context=ctx, parameter_overrides=[
        Parameter('wait_for_subscribers', value=2), Parameter('start_delay', value=0.0)])
    sent, acked = [], []
    try:
        for node, pubs in ((plant, plant.pubs), (traj, [traj.pub])):
            for pub in pubs:
                pub.publish = lambda msg, topic=pub.topic_name: sent.append(topic)
            probe = node.diagnose.publisher
            probe.publish = lambda msg, name=node.get_name(): sent.append(
                (name, msg.status[0].message))
            probe.wait_for_all_acked = lambda timeout: bool(acked)
        counts = {'/redpar/joint_states': 1, '/redpar/reference': 1}
        plant.state_pub.get_subscription_count = lambda: counts['/redpar/joint_states']
        traj.pub.get_subscription_count = lambda: counts['/redpar/reference']
        for _ in range(3):
            plant._on_tick()
            traj._on_tick()
        assert sent == [] and plant.origin is None and traj.origin is None
        counts.update(dict.fromkeys(counts, 2))
        plant._on_tick()
        traj._on_tick()
        assert sent == [('plant_simulator', 'waiting for 2 subscription(s) on '
                         '/redpar/joint_states'),
                        ('trajectory_publisher', 'waiting for 2 subscription(s) on '
                         '/redpar/reference')]
        assert plant.origin is None and plant.loop.k == 0 and traj.origin is None
        acked.append(True)
        plant._on_tick()
        traj._on_tick()
        assert sent[2:] == ['/redpar/joint_states', '/redpar/platform_state',
                            '/redpar/reference']
        assert plant.origin is not None and traj.origin is not None and traj.k == 0
        assert plant.gate.open and traj.gate.open
    finally:
        plant.destroy_node()
        traj.destroy_node()


def test_the_real_time_motion_waits_for_the_controllers_first_answer(ctx):
    """
    Check that the real-time motion waits for the controller's first answer.

    Real time with wait_for_controller: the reference rests at the start pose, and
    the motion's start keeps moving on start_delay ahead (by whole periods, the stamps
    stay on one grid), until the controller's /diagnostics status counts cycles; the
    motion then starts start_delay later. Another node's status, or the controller's
    before it answers, changes nothing. And the controller reports at once on its first
    answer, not at its next diagnostics period.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from redpar_ros.nodes.recorder import leading_stamp_ns
    from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher
    traj = TrajectoryPublisher(context=ctx, parameter_overrides=[
        Parameter('wait_for_controller', value='controller'),
        Parameter('start_delay', value=0.05)])
    dt_ns, delay_ns = traj.dt_ns, 50 * traj.dt_ns

    def status(name, cycles):
        return DiagnosticArray(status=[DiagnosticStatus(name=name, values=[
            KeyValue(key='cycles', value=str(cycles))])])
    stamps = []
    try:
        traj.pub.publish = lambda raw: stamps.append(leading_stamp_ns(bytes(raw)))
        traj._on_tick()
        first = traj.origin
        assert first is not None and traj.k == -50 and traj.diag_sub is not None
        for msg in (status('redpar/plant_simulator', 7), status('redpar/controller', 0)):
            traj._on_diagnostics(msg)
            time.sleep(0.01)
            traj._on_tick()
        assert traj.awaited == 'controller' and traj.k <= -50          # still at rest
        assert traj.origin > first and (traj.origin - first) % dt_ns == 0
        values = {}
        traj.diagnose = lambda level, text, v: values.update(v, text=text)
        traj._publish_diagnostics()
        assert values['text'].startswith('at rest until controller answers, then 0.05 s')
        traj._on_diagnostics(status('redpar/controller', 1))
        traj._on_tick()
        start, answered = traj.origin, traj.get_clock().now().nanoseconds
        assert traj.diag_sub is None and traj.waited >= 0.02
        assert 0 <= start - answered <= delay_ns, (start - answered, delay_ns)
        while traj.k < 1:                                              # into the motion
            time.sleep(0.005)
            traj._on_tick()
        assert traj.origin == start                                    # fixed from then on
        assert all((s - first) % dt_ns == 0 for s in stamps) and stamps[0] == first - delay_ns
        traj._publish_diagnostics()
        assert values['first stamp [ns]'] == stamps[0] and values['state'] == 'running'
    finally:
        traj.destroy_node()


def test_the_real_time_controller_answers_once_its_readers_have_matched(ctx):
    """
    Check that the real-time controller answers once its readers have matched.

    Real time with wait_for_subscribers: a state before the gate opens is not even
    read (here bytes that are no message: not rejected either); once the command writer
    counts its readers and the /diagnostics probe is acknowledged, it is (rejected).
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('wait_for_subscribers', value=2)])
    sent, acked = [], []
    try:
        probe = ctrl.diagnose.publisher
        probe.publish = lambda msg: sent.append(msg.status[0].message)
        probe.wait_for_all_acked = lambda timeout: bool(acked)
        ctrl.pub.get_subscription_count = lambda: 2
        ctrl._on_feedback(b'not a JointState')
        assert sent == ['waiting for 2 subscription(s) on /redpar/command']
        assert ctrl.rejected.total == 0 and not ctrl.gate.open
        acked.append(True)
        ctrl._on_feedback(b'not a JointState')
        assert ctrl.gate.open and ctrl.rejected.total == 1
    finally:
        ctrl.destroy_node()


def test_the_real_time_controller_bounds_its_qp_and_lockstep_does_not(ctx):
    """
    Check that the real-time controller bounds its QP and lockstep does not.

    Real time: the loop's controllers are real-time ones (GPC's QP gets
    gpc.qp_time_limit, also after a change of it); lockstep (sim time): exact steps.
    """
    from redpar_ros.nodes.controller import ControllerNode
    rt = _gpc_controller(ctx)
    lock = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('strategy', value='gpc'), Parameter('use_sim_time', value=True)])
    try:
        assert rt.loop.realtime and rt.loop.ctrl._settings['time_limit'] == pytest.approx(2.5e-4)
        assert not lock.loop.realtime and lock.loop.ctrl._settings['time_limit'] == 1e10
        assert rt.set_parameters([Parameter('gpc.qp_time_limit', value=2e-4)])[0].successful
        rt.loop.step(np.concatenate([Trajectory.default().initial_pose, np.zeros(3)]),
                     reference_window(Trajectory.default(), 0, 10))   # staged changes apply
        assert rt.loop.ctrl._settings['time_limit'] == pytest.approx(2e-4)
    finally:
        rt.destroy_node()
        lock.destroy_node()


def test_a_failing_preparation_leaves_the_full_cycles(ctx):
    """An exception in the preparation is counted and logged; the cycles go on, full."""
    ctrl = _gpc_controller(ctx)
    n = 30

    def broken(*_a, **_k):
        raise RuntimeError('injected')
    ctrl.loop.prepare = broken
    try:
        worst = _drive_real_time_gpc(ctrl, n)
        assert worst < 1e-12, worst           # the full steps: the offline loop's own
        assert ctrl.loop.cycles == n and ctrl.loop.prepared == 0
        assert ctrl.prepare_failures == n and ctrl.errors.count == 0
    finally:
        ctrl.destroy_node()


def test_spin_drives_ticks_and_still_runs_callbacks_when_a_tick_overruns(ctx):
    """
    Check that spin() drives ticks and still runs callbacks when a tick overruns.

    spin() calls a DrivenTick on its grid, and a tick slower than its period does not
    starve the executor: the subscription's messages are still handled between ticks.
    """
    node = rclpy.create_node('tick_probe', context=ctx)
    got, due = [], []
    loop_subscription(node, JointState, '/tick_test', lambda msg: got.append(msg))
    pub = loop_publisher(node, JointState, '/tick_test')
    ex = make_executor(ctx)
    ex.add_node(node)
    stop = []

    def slow_tick(t):            # 2 ms of work every 1 ms period, publishing each time
        due.append(t)
        pub.publish(joint_state(len(due), DRIVE_NAMES, effort=[0.0] * 4))
        end = time.monotonic() + 0.002
        while time.monotonic() < end:
            pass
        if len(due) == 200:
            stop.append('done')
    try:
        start = time.monotonic() + 0.01
        spin(ex, stop, ticks=[DrivenTick(0.001, slow_tick, start=start)])
        assert len(due) == 200
        steps = np.round(np.diff(due) / 0.001)
        assert np.allclose(np.diff(due), steps * 0.001, atol=1e-9)   # on the grid
        assert (steps >= 2).all()     # the periods an overrun missed are skipped
        assert len(got) >= 150, f'{len(got)} of 200 messages handled: starved'
    finally:
        ex.shutdown()
        node.destroy_node()


def test_the_plant_hands_its_tick_to_the_runner(ctx):
    """
    Check that the plant hands its tick over to the runner.

    Real time: drive_ticks() cancels the rclpy timer and returns one tick at the
    plant's period; lockstep has none. Driven, the plant steps and publishes as with its
    timer.
    """
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    lock = PlantSimulator(context=ctx, parameter_overrides=[
        Parameter('mode', value='lockstep'), Parameter('wait_for_subscribers', value=0)])
    real = PlantSimulator(context=ctx, parameter_overrides=[Parameter('duration', value=0.2)])
    try:
        assert drive_ticks(lock) == []
        ticks = drive_ticks(real)
        assert len(ticks) == 1 and ticks[0].period == pytest.approx(0.001)
        assert real.timer is None and drive_ticks(real) == []
        ex = make_executor(ctx)
        ex.add_node(real)
        calls, tick_at = [], ticks[0].callback

        def counted(due):
            calls.append(due)
            tick_at(due)
        ticks[0].callback = counted
        try:
            spin(ex, [], real.finished, linger=0.0, ticks=ticks)
        finally:
            ex.shutdown()
        assert real.finished.done() and real.loop.k == 200       # 0.2 s at 1 kHz
        # The plant's cycles are the handed-over ticks (before its readers match, and
        # after it finishes, a tick does nothing); a late tick catches up on the steps
        # it missed, so how many ticks stepped depends on the machine's load and is
        # asserted only as "more than one": the run was driven tick by tick.
        assert 1 < real.stats.cycles <= min(len(calls), 200 + 1)  # + the first, stepless
    finally:
        lock.destroy_node()
        real.destroy_node()


def test_the_trajectory_publisher_hands_its_tick_to_the_runner(ctx):
    """
    Check that the trajectory publisher hands its tick over to the runner.

    Real time: one tick every publish_every periods, published when driven; on sim
    time (/clock) there is no tick to hand over.
    """
    from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher
    real = TrajectoryPublisher(context=ctx, parameter_overrides=[
        Parameter('publish_every', value=5), Parameter('start_delay', value=0.0)])
    sim = TrajectoryPublisher(context=ctx, parameter_overrides=[
        Parameter('use_sim_time', value=True)])
    try:
        assert drive_ticks(sim) == []
        ticks = drive_ticks(real)
        assert len(ticks) == 1 and ticks[0].period == pytest.approx(0.005)
        assert real.timer is None
        ex = make_executor(ctx)
        ex.add_node(real)
        stop, tick = [], ticks[0]
        publish = tick.callback

        def counted(due):
            publish(due)
            if real.stats.cycles >= 20:
                stop.append('done')
        tick.callback = counted
        try:
            spin(ex, stop, ticks=ticks)
        finally:
            ex.shutdown()
        assert real.stats.cycles >= 20 and real.k is not None and real.k >= 0
    finally:
        real.destroy_node()
        sim.destroy_node()


def test_spin_ends_when_the_context_is_shut_down():
    """
    Check that spin() ends when the context is shut down from within.

    A context shut down from within (rclpy.shutdown in a callback) ends spin(): it
    returns, or the executor's ExternalShutdownException comes out (run_node catches
    it), with no signal and no future to end it.
    """
    import threading

    from rclpy.executors import ExternalShutdownException
    with rclpy_context(DOMAIN_ID) as context:
        node = rclpy.create_node('shutdown_probe', context=context)
        ex = make_executor(context)
        ex.add_node(node)
        node.create_timer(0.05, context.try_shutdown)
        stop = []
        guard = threading.Timer(10.0, stop.append, ('not ended by the shutdown',))
        guard.start()                   # only so that a failure does not hang the suite
        try:
            spin(ex, stop)
        except ExternalShutdownException:
            pass
        finally:
            guard.cancel()
        assert stop == [] and not context.ok()
        ex.shutdown()
        node.destroy_node()


def test_the_plant_stamps_on_the_system_clock_when_it_runs_at_another_rate(ctx, monkeypatch):
    """
    Check that a real-time plant's stamps follow the system clock, not its own count.

    The ticks keep the monotonic clock; the system clock (ROS time) can run at another
    rate (slewed: 5 ms/s seen on this VM, when every state became 5 ms older a second and
    the controller refused them all as stale after 2 s). Here the system clock runs 10 %
    fast: every stamp must stay within 2 ms of the system clock when it is made (a
    count from step 0 would fall 30 ms behind in the 0.3 s run).
    """
    from redpar_ros.nodes import plant_simulator
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    mono0, wall0 = time.monotonic_ns(), time.time_ns()
    fast = lambda: wall0 + round(1.1 * (time.monotonic_ns() - mono0))  # noqa: E731
    monkeypatch.setattr(plant_simulator.time, 'time_ns', fast)
    real = PlantSimulator(context=ctx, parameter_overrides=[Parameter('duration', value=0.3)])
    stamps = []
    messages = real._messages

    def recorded():
        stamp, msgs = messages()
        stamps.append((stamp, fast()))
        return stamp, msgs
    real._messages = recorded
    try:
        ticks = drive_ticks(real)
        ex = make_executor(ctx)
        ex.add_node(real)
        try:
            spin(ex, [], real.finished, linger=0.0, ticks=ticks)
        finally:
            ex.shutdown()
        assert real.finished.done() and len(stamps) > 100
        behind = [(now - stamp) * 1e-6 for stamp, now in stamps]   # [ms]
        assert 0.0 <= min(behind) and max(behind) < 2.0, (min(behind), max(behind))
        # on step 0's grid, the offset taken over each time it moved 0.1 ms (here every
        # ~1 ms of the run)
        assert real.clock_resyncs > 100 and stamps[0][0] == real.origin
    finally:
        real.destroy_node()


def test_a_parameter_set_of_a_wrong_type_is_refused_not_fatal(ctx):
    """
    Check that gains of a wrong type are refused by name and the node goes on.

    ``idc.kp`` and ``idc.kd`` are dynamically typed (a number or three): a string, a
    byte array, bools, strings or an unset value reach the node's callback, which
    refuses them naming the gain (until 2026-12-16 a string or a byte array raised a
    plain ValueError there: rclpy's FATAL "Exception in 'services' callback"), and
    nothing changes; a good set is taken after.
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx)
    try:
        for name, bad, says in (
                ('idc.kp', 'abc', "idc: kp must be a list of 3 numbers, got 'abc'"),
                ('idc.kp', [b'a', b'b', b'c'], 'idc: kp must be a list of 3 numbers'),
                ('idc.kp', ['a', 'b', 'c'], "idc: kp must be a list of 3 numbers, got ['a'"),
                ('idc.kd', True, 'idc: kd must be a list of 3 numbers, got True'),
                ('idc.kd', [True, False, True], 'idc: kd must be a list of 3 numbers'),
                ('idc.kp', [1.0, 2.0], 'idc: kp must have 3 values, got 2')):
            res = ctrl.set_parameters([Parameter(name, value=bad)])[0]
            assert not res.successful and says in res.reason, (bad, res.reason)
            assert list(ctrl.get_parameter(name).value) == [18000.0 if name == 'idc.kp'
                                                            else 400.0] * 3
            assert ctrl.loop.pending == {}
        # an unexpected error of a check is a refusal too, never an exception into rclpy

        def boom(changes):
            raise RuntimeError('injected')
        request, ctrl.loop.request = ctrl.loop.request, boom
        res = ctrl.set_parameters([Parameter('idc.kp', value=1.0)])[0]
        assert not res.successful and "['idc.kp']: RuntimeError: injected" in res.reason
        ctrl.loop.request = request
        assert ctrl.set_parameters([Parameter('idc.kp', value=17000.0)])[0].successful
        assert ctrl.loop.pending == {('idc', 'kp'): (17000.0,) * 3}
    finally:
        ctrl.destroy_node()


def test_feedback_with_an_effort_beyond_the_torque_limit_is_rejected(ctx):
    """
    Check that an effort the drives cannot have applied is rejected and changes nothing.

    The plant saturates its torques at the limit (20 N m): an effort beyond it (by more
    than round-off) is corrupt, and the message is rejected with the reason before the
    loop sees it (its watchdog not fed). Efforts at the limit are the plant's own.
    """
    from redpar_ros.nodes.controller import ControllerNode
    ctrl = ControllerNode(context=ctx, parameter_overrides=[
        Parameter('feedback_timeout', value=5.0)])
    q = RobotModel.default().drive_angles(Trajectory.default().initial_pose).tolist()
    try:
        for effort, drives in (([1e6] * 4, DRIVE_NAMES),
                               ([0.0, 20.001, 0.0, -1e300], ['drive_2', 'drive_4'])):
            before = ctrl.rejected.total
            ctrl._on_feedback(serialize_message(joint_state(time.time_ns(), DRIVE_NAMES, q,
                                                            [0.0] * 4, effort)))
            assert ctrl.rejected.total == before + 1
            assert (f'/redpar/joint_states: effort of {list(drives)} is beyond the torque '
                    'limit 20 N m' in ctrl.rejected.last_reason), ctrl.rejected.last_reason
            assert ctrl.loop.feedback.last is None and ctrl.fb is None   # nothing used
        limit = [20.0, -20.0, 20.0 * (1 + 1e-10), -20.0]   # saturated (and round-off)
        ctrl._on_feedback(serialize_message(joint_state(time.time_ns(), DRIVE_NAMES, q,
                                                        [0.0] * 4, limit)))
        assert ctrl.rejected.total == 2 and ctrl.loop.feedback.last is not None
        assert ctrl.fb[1][2].tolist() == limit   # (kept for the cycle: no reference yet)
    finally:
        ctrl.destroy_node()
