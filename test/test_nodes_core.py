"""
The per-cycle core of the nodes (redpar_ros.loop) and their conversions (nodes.common).

No node is started here: ControlLoop, the reference windows, the command hold
and the step schedule are plain classes; the conversions are checked on
messages built in the test.
"""

import math

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS, make_controller, ParameterError
from redpar_ros.estimation import EncoderStateEstimator
from redpar_ros.loop import (
    CommandHold,
    ControlLoop,
    CycleStats,
    reference_window,
    shift_window,
    StepSchedule,
    Watchdog,
)
from redpar_ros.plant import Plant

DT = 0.001
STRATEGIES = sorted(CONTROLLERS)


def closed_loop(model, traj, strategy, n, switch=None, noise=0.0):
    """Run the offline loop through ControlLoop; ``switch`` = (cycle, strategy)."""
    plant = Plant(model, dt=DT, noise_std_m=noise)
    plant.reset(traj.initial_pose)
    loop = ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose)
    pose, u_all = [], []
    for k in range(n):
        if switch and k == switch[0]:
            loop.request({'strategy': switch[1]})
        q, qd = plant.encoders()
        X = loop.estimate(q, qd)
        u = loop.step(X, traj.window(k, loop.rows_needed - 1), u_applied=plant.last_applied)
        pose.append(plant.pose)
        u_all.append(u)
        plant.step(u)
    return loop, np.array(pose), np.array(u_all)


# --------------------------------------------------------------- ControlLoop
@pytest.mark.parametrize('strategy', ['idc', 'smc'])
def test_control_loop_is_the_plain_controller(model, traj, strategy):
    """Without changes ControlLoop does exactly what make_controller + reset + step do."""
    loop = ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose)
    ctrl = make_controller(strategy, model, DT)
    est = EncoderStateEstimator(model, initial_pose=traj.initial_pose)
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    for k in range(200):
        q, qd = plant.encoders()
        X = est.update(q, qd)
        assert np.array_equal(loop.estimate(q, qd), X)
        if k == 0:
            ctrl.reset(X)
        u = ctrl.step(X, traj.window(k, loop.horizon))
        assert np.array_equal(loop.step(X, traj.window(k, loop.horizon)), u)
        plant.step(u)


@pytest.mark.parametrize('changes, match', [
    ({'strategy': 'pid'}, "unknown strategy 'pid'"),
    ({('idc', 'kp'): -1.0}, r'idc: kp must be in .*\[0, 1e\+08\], got -1'),
    ({'preload': 100.0}, 'preload must be below the torque limit 20 N m, got 100'),
    ({('smc', 'P'): 0.0}, 'smc: P must be in'),
    ({('idc', 'feedforward'): 'none'}, 'feedforward must be one of sample, zoh'),
])
def test_bad_changes_are_rejected_and_change_nothing(model, changes, match):
    loop = ControlLoop(model, DT, 'idc')
    before = {name: loop.params(name) for name in ('idc', 'smc')}
    with pytest.raises(ParameterError, match=match):
        loop.request(changes)
    assert loop.pending == {}
    assert {name: loop.params(name) for name in ('idc', 'smc')} == before
    assert loop.strategy == 'idc'


@pytest.mark.skipif('gpc' not in CONTROLLERS, reason='gpc not registered')
def test_horizon_longer_than_the_preview_is_rejected(model):
    loop = ControlLoop(model, DT, 'idc')
    loop.max_horizon = 10
    loop.request({('gpc', 'horizon'): 10})
    with pytest.raises(ParameterError, match='horizon 20 needs 21 reference points, '
                                             'the reference carries 11'):
        loop.request({('gpc', 'horizon'): 20})


def test_changes_wait_for_the_cycle_boundary(model, traj):
    loop = ControlLoop(model, DT, 'idc', initial_pose=traj.initial_pose)
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    loop.step(X, traj.window(0, 1))
    loop.request({'strategy': 'smc', ('idc', 'kp'): 20000.0})
    assert loop.strategy == 'idc' and loop.params('idc')['kp'] == (18000.0,) * 3
    loop.step(X, traj.window(1, 1))
    assert loop.strategy == 'smc' and loop.params('idc')['kp'] == (20000.0,) * 3
    assert [(s.source, s.target, s.cycle) for s in loop.switches] == [('idc', 'smc', 1)]


@pytest.mark.parametrize('source, target', [(a, b) for a in STRATEGIES for b in STRATEGIES
                                            if a != b])
@pytest.mark.parametrize('at', [700, 1300])  # on the lead-in line; on the first arc
def test_switching_is_bumpless(model, traj, source, target, at):
    """
    The torque step a switch adds is below the new law's own step in tracking.

    The bump left is the laws' own difference at the same state (GPC and IDC
    differ by ~2 mN m on the arc), not a transient of the switch.
    """
    loop, pose, u = closed_loop(model, traj, source, at + 300, switch=(at, target))
    rec = loop.switches[0]
    print(f'{source}->{target} at {at}: bump {rec.bump:.3g} N m, jump {rec.jump:.3g} N m, '
          f'steady step {rec.steady:.3g} N m, bump/steady {rec.ratio:.3g}')
    assert rec.steady is not None and rec.steady > 0
    assert rec.bump < rec.steady and rec.bump < 5e-3
    assert rec.jump == pytest.approx(np.abs(u[at] - u[at - 1]).max())
    err = np.linalg.norm(pose[:, :2] - traj.positions[:len(pose), :2], axis=1)
    assert err.max() < 2e-6


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_prepare_is_skipped_where_it_must_not_act(model, traj, strategy):
    """
    Check that ControlLoop.prepare is skipped where it must not act.

    ControlLoop.prepare: nothing before the first step, with changes staged or after a
    restart; a prepared window changes nothing for laws that do not prepare.
    """
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    loop = ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose)
    plain = ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose)
    assert not loop.prepare(traj.window(0, 10))           # not started
    for k in range(3):
        w = traj.window(k, 10)
        loop.prepare(w)
        u, u_plain = loop.step(X, w), plain.step(X, traj.window(k, 10))
        if strategy == 'gpc':  # linearised at its prediction: second order off (GPC tests)
            np.testing.assert_allclose(u, u_plain, rtol=0, atol=1e-9)
        else:
            np.testing.assert_array_equal(u, u_plain)
    w = traj.window(3, 10)
    assert loop.prepare(w) == (strategy == 'gpc')          # only GPC prepares
    loop.request({'preload': 2.0})
    assert not loop.prepare(w)                             # staged: the step applies them
    loop.step(X, w)
    assert loop.params()['preload'] == 2.0
    loop.request_restart()
    assert not loop.prepare(traj.window(4, 10))
    assert loop.prepared == (2 if strategy == 'gpc' else 0)


def test_prepared_gpc_switches_and_restarts_cleanly(model, traj):
    """
    Check that a prepared GPC switches and restarts cleanly.

    A switch away from a prepared GPC and back, and a restart: the same torques as a
    loop that never prepares (a stale preparation is never used).
    """
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    loop = ControlLoop(model, DT, 'gpc', initial_pose=traj.initial_pose)
    plain = ControlLoop(model, DT, 'gpc', initial_pose=traj.initial_pose)
    events = {5: {'strategy': 'idc'}, 8: {'strategy': 'gpc'}}
    for k in range(14):
        for lp in (loop, plain):
            if k in events:
                lp.request(events[k])
            if k == 11:
                lp.request_restart()
        w = traj.window(k, 10)
        u = loop.step(X, w)
        if k % 2:
            loop.prepare(traj.window(k + 1, 10))   # prepared, then a new window object comes
        u_plain = plain.step(X, traj.window(k, 10))
        np.testing.assert_allclose(u, u_plain, rtol=0, atol=1e-12, err_msg=f'cycle {k}')


def test_restart_after_stale_feedback(model, traj):
    loop = ControlLoop(model, DT, 'smc', feedback_timeout=0.01)
    assert not loop.feedback_stale(0.0)  # not started: waiting, not stale
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    loop.note_feedback(0.0)
    loop.step(X, traj.window(0, 1))
    loop.note_feedback(0.001)
    assert not loop.feedback_stale(0.005) and not loop._restart
    assert loop.feedback_stale(0.5)
    loop.note_feedback(0.5, restart=False)  # lockstep: no restart
    assert not loop._restart
    loop.note_feedback(0.6)  # real time: a gap of 100 ms
    assert loop._restart and not loop.feedback_stale(0.6005)
    loop.step(X, traj.window(1, 1))
    assert not loop._restart


def test_short_window_is_counted(model, traj):
    loop = ControlLoop(model, DT, 'idc', initial_pose=traj.initial_pose)
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    loop.step(X, traj.window(0, 0))
    assert loop.short == 1
    loop.step(X, traj.window(1, 5))  # longer than needed: trimmed
    assert loop.short == 1


# --------------------------------------------------------------- reference windows
def test_reference_window_is_the_trajectory_window(traj):
    for k in (0, 500, traj.n_samples + 3):
        a, b = reference_window(traj, k, 10), traj.window(k, 10)
        assert np.array_equal(a.y, b.y) and np.array_equal(a.ydot, b.ydot)


def test_reference_window_before_the_start_holds_the_start(traj):
    w = reference_window(traj, -3, 10)
    assert np.array_equal(w.y[:4], np.repeat(traj.positions[:1], 4, axis=0))
    assert np.array_equal(w.y[4:], traj.positions[1:8])
    assert np.allclose(w.t, np.arange(-3, 8) * DT)


def test_looping_plays_back_and_forth(traj):
    N = traj.n_samples
    w = reference_window(traj, N - 3, 5, loop=True)
    idx = [N - 3, N - 2, N - 1, N - 2, N - 3, N - 4]
    assert np.array_equal(w.y, traj.positions[idx])
    assert np.array_equal(w.ydot[3:], -traj.velocities[idx[3:]])
    w = reference_window(traj, 2 * (N - 1) + 7, 0, loop=True)
    assert np.array_equal(w.y[0], traj.positions[7])


def test_shift_window(traj):
    w = traj.window(100, 10)
    assert shift_window(w, 0.0, DT) is w
    s = shift_window(w, 3 * DT, DT)
    assert np.allclose(s.y, w.y[3:], atol=1e-15, rtol=0) and len(s.t) == 8
    s = shift_window(w, 2.4e-3, DT)  # 2 rows and 0.4 ms, against the analytic sample
    for i in range(len(s.t) - 1):  # third-order Taylor: ~ tau^4 x snap
        y, yd, ydd = traj.sample(0.1 + 2.4e-3 + i * DT)
        assert np.allclose(s.y[i], y, atol=1e-12, rtol=0)
        assert np.allclose(s.ydot[i], yd, atol=1e-8, rtol=0)
        assert np.allclose(s.yddot[i], ydd, atol=1e-5, rtol=0)
    assert shift_window(w, 11 * DT, DT) is None
    s = shift_window(w, -0.5e-3, DT)  # a newer reference: extrapolated back
    y, _, _ = traj.sample(0.1 - 0.5e-3)
    assert np.allclose(s.y[0], y, atol=1e-11, rtol=0)


def test_window_shifter_equals_shift_window(traj):
    """
    Check that the controller's fast re-sampling equals shift_window.

    The fast re-sampling of the controller equals shift_window to rounding, and the
    analytic trajectory as shift_window does (which the test above checks).
    """
    from redpar_ros.loop import WindowShifter
    w = traj.window(1500, 10)
    fast = WindowShifter(w, DT)
    assert fast.at(0.0) is w and fast.at(11 * DT) is None
    rng = np.random.default_rng(5)
    for offset in [3 * DT, 2.4e-3, -0.5e-3, 1e-9, 10.9 * DT, *rng.uniform(-1e-3, 1e-2, 40)]:
        want = shift_window(w, offset, DT)
        for rows in (None, 1, 2, 11, 40):
            got = fast.at(offset, rows)
            n = len(want.t) if rows is None else min(len(want.t), rows)
            assert len(got.t) == n
            scale = np.abs(np.hstack([w.y, w.ydot, w.yddot])).max()
            for a, b in ((got.t, want.t[:n]), (got.y, want.y[:n]), (got.ydot, want.ydot[:n]),
                         (got.yddot, want.yddot[:n])):
                assert np.allclose(a, b, rtol=0, atol=4e-16 * scale), offset


# --------------------------------------------------------------- timing helpers
def test_command_hold():
    hold = CommandHold(0.01)
    u, state = hold.torque(0.0)
    assert state == 'waiting' and not u.any()
    hold.accept([1.0, 2.0, 3.0, 4.0], 1.0)
    u, state = hold.torque(1.005)
    assert state == 'ok' and u.tolist() == [1.0, 2.0, 3.0, 4.0]
    u, state = hold.torque(1.0101)
    assert state == 'timeout' and not u.any() and hold.timeouts == 1
    hold.torque(1.02)
    assert hold.timeouts == 1
    hold.accept(np.ones(4), 1.03)
    assert hold.torque(1.031)[1] == 'ok'


def test_step_schedule_catches_up_and_skips():
    s = StepSchedule(0.001, max_catch_up=5)
    assert s.due(10.0) == 0
    assert s.due(10.0011) == 1
    assert s.due(10.0031) == 2  # a late tick takes what it owes
    assert s.due(10.0031) == 0
    assert s.due(10.1031) == 5 and s.skipped == 95
    assert s.due(10.1041) == 1
    assert math.isclose(s.offset, 0.095)


def test_a_late_tick_catches_up_as_the_drives_would_have_held(model, traj):
    """
    Check that a late tick catches up as the drives would have held.

    A plant tick 40 ms late takes every period owed, each with the torque the hold
    gave at its own time (the command until it timed out, then zero): the same
    states, bit for bit, as a plant ticked on time through the stall; 1 s is caught
    up (MAX_CATCH_UP), and only beyond it are periods skipped.
    """
    from redpar_ros.loop import MAX_CATCH_UP, PlantLoop

    def run(ticks):
        plant = Plant(model, dt=DT)
        plant.reset(traj.initial_pose)
        loop = PlantLoop(plant, timeout=0.01)
        loop.tick(0.0)
        loop.hold.accept([0.5, -0.2, 0.1, 0.0], 0.0)
        applied, timed_out = [], []
        for t in ticks:
            timed_out.append(loop.tick(t))
            applied.append(loop.applied.copy())
        return loop, applied, timed_out

    late, _, late_out = run([0.0005 + 0.001, 0.0005 + 0.041])  # one step, then 40 owed
    on_time, applied, out = run([0.0005 + 0.001 * i for i in range(1, 42)])
    assert late.k == on_time.k == 41 and late.schedule.skipped == 0
    assert np.array_equal(late.plant.state, on_time.plant.state)
    # the steps at 1.5-9.5 ms (within 10 ms of the command) held it, the rest zero
    assert sum(a.any() for a in applied) == 9 and not applied[-1].any()
    assert late_out == [False, True] and sum(out) == 1 and late.hold.timeouts == 1
    assert late.state == on_time.state == 'timeout'
    assert MAX_CATCH_UP == 1.0 and late.schedule.max_catch_up == 1000
    loop, _, _ = run([2.5])  # a longer stall: 1 s caught up, the rest skipped
    assert loop.k == 1000 and loop.schedule.skipped == 1500


def test_watchdog_and_cycle_stats():
    w = Watchdog(0.1)
    assert w.expired(0.0) and w.age(0.0) == math.inf
    w.feed(1.0)
    assert not w.expired(1.05) and w.expired(1.2)
    c = CycleStats(0.001)
    for i in range(10):
        c.start(i * 0.001)
        c.work(0.0002)
    c.start(0.0125)  # 3.5 periods after the last one: late
    c.work(0.002)  # longer than a period: late
    snap = c.snapshot(0.013)
    assert snap['late'] == 2 and snap['cycles_total'] == 11
    assert math.isclose(snap['compute_median_s'], 0.0002)
    assert math.isclose(snap['compute_max_s'], 0.002)
    assert math.isclose(snap['rate_hz'], 11 / 0.013)


def test_plant_loop_holds_times_out_and_stops(model, traj):
    from redpar_ros.loop import PlantLoop
    from redpar_ros.plant import PlantError
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    loop = PlantLoop(plant, timeout=0.01, steps=30)
    assert not loop.tick(0.0) and loop.k == 0  # the first tick starts the time line
    loop.hold.accept([0.5, 0.0, 0.0, 0.0], 0.0)
    assert not loop.tick(0.0051) and loop.k == 5 and loop.state == 'ok'
    assert loop.applied.tolist() == [0.5, 0.0, 0.0, 0.0]
    assert loop.tick(0.0121)  # the command timed out: zero torque, reported once
    assert loop.k == 12 and loop.state == 'timeout' and not loop.applied.any()
    assert not loop.tick(0.0131)
    loop.hold.accept([0.1, 0.0, 0.0, 0.0], 0.014)
    assert not loop.tick(0.0141) and loop.state == 'ok' and loop.applied[0] == 0.1
    # Late (a plant process stalled for 1 s, e.g. in a DDS write), with at most 10
    # periods caught up: the rest skipped, and the command held from before timed out:
    # the steps caught up apply zero torque.
    loop.schedule.max_catch_up = 10
    assert loop.tick(1.0)
    assert loop.k == 24 and loop.schedule.skipped == 1000 - 24
    assert loop.state == 'timeout' and not loop.applied.any()
    with pytest.raises(PlantError, match='finite'):
        loop.advance([np.nan] * 4)  # refused, not a fault
    assert not loop.fault
    loop.tick(2.0)
    assert loop.k == 30 and loop.done and not loop.advance(np.zeros(4))
    loop = PlantLoop(plant, timeout=0.01)
    assert loop.advance([1e3, -1e3, 0.0, 0.0]) and loop.saturated == 1
    assert np.abs(loop.applied).max() == model.torque_limit.max()


@pytest.mark.parametrize('extra', [{'noise_std_m': 2e-6}, {'backlash': 0.002}],
                         ids=['noise', 'backlash'])
def test_prepared_steps_equal_the_ticks_own_bit_for_bit(model, traj, extra):
    """
    Check that PlantLoop.prepare's steps equal the tick's own, bit for bit.

    PlantLoop.prepare (the step computed when the answer arrives, before the tick)
    gives exactly the states, sensor readings and torques of the tick computing it:
    with encoder noise (its random stream) and with backlash, through commands
    early, late and twice in a period, ticks late by several periods and timeouts.
    """
    from redpar_ros.loop import PlantLoop
    rng = np.random.default_rng(7)
    loops = []
    for _ in range(2):
        plant = Plant(model, dt=DT, seed=3, **extra)
        plant.reset(traj.initial_pose)
        loops.append(PlantLoop(plant, timeout=0.004))
    ahead, plain = loops
    t, used, seen = 0.0, 0, set()
    for k in range(400):
        late = DT * rng.choice([0.1, 0.4, 1.2, 3.3], p=[0.8, 0.1, 0.07, 0.03])
        t += DT
        now = t + late
        ahead.tick(now)
        plain.tick(now)
        got = ahead.prepared_result
        used += got is not None
        if got is None:
            got = ahead.plant.encoders()
        want = plain.plant.encoders()
        for a, b in zip(got, want):
            assert a.tolist() == b.tolist(), k
        assert ahead.plant.state.tolist() == plain.plant.state.tolist(), k
        assert ahead.k == plain.k and ahead.state == plain.state, k
        assert ahead.applied.tolist() == plain.applied.tolist(), k
        seen.add(plain.state)
        t = max(t, now - 0.5 * DT)  # the time line moves on after a late tick
        for _ in range(rng.choice([0, 1, 2], p=[0.1, 0.8, 0.1])):  # commands before the tick
            u = rng.uniform(-0.3, 0.3, 4)
            when = now + 0.0001
            ahead.hold.accept(u, when)
            plain.hold.accept(u, when)
            ahead.prepare(ahead.hold.u, after=ahead.plant.encoders)
    assert used > 250 and {'ok', 'timeout'} <= seen  # the prepared path did the work


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_a_controller_started_mid_motion_catches_the_reference(model, traj, strategy):
    """
    Check that a controller started mid-motion catches the reference.

    The controller's first cycle comes 1.04 s into the motion, with the robot still
    at rest at the trajectory's start, 15 cm away (as the node's first answer after its
    readers' wait, seen in CI): the loop estimates from the encoders every cycle (the
    first fit seeded with the reference pose, ``guess``) and brings the robot onto the
    reference, within 10 um in 1.5 s. (Before the estimator's fix its second fit
    started out of the workspace, and every reading after the first was refused.)
    Without a take-over (``takeover_time`` 0: the laws close the gap at once, the
    hardest case for the estimator; the take-over itself: test_takeover.py).
    """
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    loop = ControlLoop(model, DT, strategy, takeover_time=0.0)
    k0, err = 1040, []
    for k in range(k0, traj.n_samples + 300):
        q, qd = plant.encoders()
        window = traj.window(min(k, traj.n_samples - 1), loop.next_horizon)
        u = loop.step(loop.estimate(q, qd, guess=window.y[0]), window)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= model.torque_limit + 1e-9)
        plant.step(u)
        ref = traj.window(min(k + 1, traj.n_samples - 1), 0).y[0]
        err.append(np.linalg.norm(plant.pose[:2] - ref[:2]))
    err = np.array(err)
    assert err[0] > 0.1                                   # it did start far away
    assert err[1500:].max() < 10e-6, err[1500:].max()     # [m]


# --------------------------------------------------------------- bad arguments
NAN = float('nan')


@pytest.mark.parametrize('value', [NAN, -1.0, 0.0, -math.inf, 'fast', True, None])
def test_a_bad_feedback_timeout_is_refused_by_name(model, value):
    with pytest.raises(ParameterError, match=r'feedback_timeout must be a time > 0 s \(inf: '
                                             r'none\), got ' + repr(value).replace('(', r'\(')):
        ControlLoop(model, DT, 'idc', feedback_timeout=value)
    loop = ControlLoop(model, DT, 'idc', feedback_timeout=0.01)
    assert ControlLoop(model, DT, 'idc').feedback.timeout == math.inf   # (the default: none)
    with pytest.raises(ParameterError, match='feedback_timeout must be a time > 0 s'):
        loop.feedback.timeout = value
    assert loop.feedback.timeout == 0.01


@pytest.mark.parametrize('kwargs, match', [
    ({'timeout': NAN}, r'timeout must be a time > 0 s \(inf: none\), got nan'),
    ({'timeout': -1.0}, r'timeout must be a time > 0 s \(inf: none\), got -1.0'),
    ({'timeout': 0.01, 'steps': -5}, r'steps must be in \[0, inf\], got -5'),
    ({'timeout': 0.01, 'steps': 2.5}, r'steps must be an integer, got 2.5'),
    ({'timeout': 0.01, 'steps': math.inf}, r'steps must be finite, got inf'),
    ({'timeout': 0.01, 'max_catch_up': -1}, r'max_catch_up must be in \[1, inf\], got -1'),
    ({'timeout': 0.01, 'max_catch_up': 0}, r'max_catch_up must be in \[1, inf\], got 0'),
    ({'timeout': 0.01, 'max_catch_up': NAN}, r'max_catch_up must be finite, got nan'),
    ({'timeout': 0.01, 'max_catch_up': 'ten'}, r"max_catch_up must be a number .*got 'ten'"),
])
def test_bad_plant_loop_arguments_are_refused_by_name(model, kwargs, match):
    from redpar_ros.loop import PlantLoop
    plant = Plant(model, dt=DT)
    with pytest.raises(ParameterError, match=match):
        PlantLoop(plant, **kwargs)
    loop = PlantLoop(plant, timeout=0.01)
    with pytest.raises(ParameterError, match='timeout must be a time > 0 s'):
        loop.hold.timeout = NAN
    assert loop.hold.timeout == 0.01
    with pytest.raises(ParameterError, match=r'dt must be in \(0, inf\], got 0'):
        StepSchedule(0.0)
    with pytest.raises(ParameterError, match='timeout must be a time > 0 s'):
        Watchdog(-1.0)


@pytest.mark.parametrize('changes, match', [
    ({'bogus': 1}, r"unknown change 'bogus'; known: strategy, redundancy, preload, "
                   r'preload_pattern and \(strategy, gain\) pairs'),
    ({('pid', 'kp'): 1.0}, r"unknown strategy 'pid' in the change \('pid', 'kp'\); known: "),
    ({('idc', 'bogus'): 1.0}, r"idc: idc has no parameter 'bogus'"),
    ({('idc',): 1.0}, r"unknown change \('idc',\)"),
    ({'strategy': 'smc', 'kp': 1.0}, r"unknown change 'kp'"),
    ({('gpc', 'horizon'): NAN}, r'gpc: horizon must be finite, got nan'),
    ({('gpc', 'horizon'): math.inf}, r'gpc: horizon must be finite, got inf'),
    ({('idc', 'kp'): 'abc'}, r"idc: kp must be a list of 3 numbers, got 'abc'"),
    ({('idc', 'kp'): {'a': 1}}, r"idc: kp must be a list of 3 numbers, got \{'a': 1\}"),
])
def test_unknown_or_bad_changes_are_refused_by_name(model, changes, match):
    loop = ControlLoop(model, DT, 'idc')
    loop.request({('smc', 'eta'): 1.0})
    before = {name: loop.params(name) for name in STRATEGIES}
    with pytest.raises(ParameterError, match=match):
        loop.request(changes)
    assert loop.pending == {('smc', 'eta'): 1.0}
    assert {name: loop.params(name) for name in STRATEGIES} == before
    assert loop.strategy == 'idc'


def _loop_pair(model, traj, strategy, n=5):
    """Two loops stepped alike n times on a plant's states (torque applied reported)."""
    loops = [ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose) for _ in range(2)]
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    applied = None
    for k in range(n):
        X = plant.state
        for loop in loops:
            u = loop.step(X, traj.window(k, 10), u_applied=applied)
        applied = plant.step(u).applied
    return loops, plant, applied


@pytest.mark.parametrize('strategy', STRATEGIES)
@pytest.mark.parametrize('bad, match', [
    ({'u_applied': [1e6, 0.0, 0.0, 0.0]},
     r"u_applied of \['drive_1'\] is beyond the torque limit 20 N m: got \[1000000.0, 0.0"),
    ({'u_applied': [NAN, 0.0, 0.0, 0.0]}, r'u_applied must be finite, got \[nan'),
    ({'u_applied': [0.0, 0.0, 0.0]}, r'u_applied must have shape \(4,\), got \(3,\)'),
    ({'X': np.full(6, NAN)}, r'must be finite, got \[nan'),
], ids=['effort-huge', 'effort-nan', 'effort-short', 'state-nan'])
def test_a_refused_loop_step_changes_nothing(model, traj, strategy, bad, match):
    """The next steps of a loop that refused a bad state or torque report equal a clean one's."""
    (clean, dirty), plant, applied = _loop_pair(model, traj, strategy)
    X = plant.state
    args = {'X': X, 'u_applied': applied, **bad}
    with pytest.raises(ValueError, match=match):
        dirty.step(args['X'], traj.window(5, 10), u_applied=args['u_applied'])
    assert dirty.cycles == clean.cycles and dirty.late_steps == clean.late_steps
    for k in range(5, 8):
        u = clean.step(X, traj.window(k, 10), u_applied=applied)
        assert np.array_equal(dirty.step(X, traj.window(k, 10), u_applied=applied), u)
        applied = plant.step(u).applied
        X = plant.state


def test_a_first_step_on_a_bad_reference_starts_nothing(model, traj):
    """A NaN reference at the first step: no take-over from it (it would never end)."""
    from redpar_ros.trajectory import ReferenceWindow
    clean, dirty = (ControlLoop(model, DT, 'idc', initial_pose=traj.initial_pose)
                    for _ in range(2))
    w = traj.window(1500, 10)              # moving: the robot at rest is off it
    X = np.concatenate([traj.initial_pose, np.zeros(3)])
    y = w.y.copy()
    y[0, 1] = NAN
    with pytest.raises(ValueError, match=r'reference y\[0\] must be finite'):
        dirty.step(X, ReferenceWindow(w.t, y, w.ydot, w.yddot))
    assert dirty.takeover is None and dirty.cycles == 0 and dirty.takeovers == 0
    assert np.array_equal(dirty.step(X, w), clean.step(X, w))
    assert dirty.takeovers == clean.takeovers == 1


def test_the_plants_saturated_torque_is_a_valid_report(model, traj):
    """Efforts exactly at the limit (the plant's clipping) pass the loop's check."""
    (loop, _), plant, _ = _loop_pair(model, traj, 'smc')
    applied = plant.saturate([1e3, -1e3, 1e3, -1e3]).applied
    loop.step(plant.state, traj.window(5, 10), u_applied=applied)
    assert loop.ctrl.last_u.tolist() != [20.0, -20.0, 20.0, -20.0]   # (its own command now)
    assert loop.cycles == 6
