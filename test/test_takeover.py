"""
The take-over (redpar_ros.loop.Takeover): a smooth blend onto the reference.

A law started or restarted with the robot off the reference tracks a smooth blend
from the state it finds onto the reference.

The blend is checked against its own definition (the state at its start, the
reference from its end on, bit for bit) and against finite differences of itself;
the closed loop against the same loop without a take-over (the torque it saves, the
error it leaves), and offline runs that start on the reference against runs with
no take-over at all (equal bit for bit).
"""

import math

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS, ParameterError
from redpar_ros.loop import (
    ControlLoop,
    G_PEAK,
    H_PEAK,
    Takeover,
    TAKEOVER_ACCELERATION,
    TAKEOVER_DEVIATION,
    TAKEOVER_MIN_TIME,
    TAKEOVER_POSITION_ACCELERATION,
)
from redpar_ros.plant import Plant

DT = 0.001
STRATEGIES = sorted(CONTROLLERS)
K0 = 1040  # a sample 1.04 s into the motion: the reference 15 cm from the start pose


# --------------------------------------------------------------- the blend itself
def test_the_blend_starts_at_the_state_and_joins_the_reference(traj):
    """
    Check that the blend starts at the state and joins the reference.

    At its start the blended reference has the state's pose and velocity and the
    reference's acceleration; from t0 + T on the rows are the reference's, bit for bit;
    in between pose, velocity and acceleration are each other's derivatives (central
    differences of the blend, an independent check of the closed forms).
    """
    T, t0 = 0.2, 3.0
    e_p, e_v = np.array([0.03, -0.02, 0.1]), np.array([-0.2, 0.1, 0.5])
    tk = Takeover(t0, e_p, e_v, T)
    w = traj.window(K0, 10)
    b = tk.apply(w, t0, DT)
    np.testing.assert_allclose(b.y[0], w.y[0] + e_p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.ydot[0], w.ydot[0] + e_v, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(b.yddot[0], w.yddot[0])
    np.testing.assert_array_equal(b.t, w.t)
    # rows from t0 + T on: the reference's, bit for bit; a window wholly past: itself
    late = tk.apply(w, t0 + T - 5 * DT, DT)
    np.testing.assert_array_equal(late.y[5:], w.y[5:])
    np.testing.assert_array_equal(late.ydot[5:], w.ydot[5:])
    assert not np.array_equal(late.y[4], w.y[4])
    assert tk.apply(w, t0 + T, DT) is w and tk.over(t0 + T) and not tk.over(t0 + T - 1e-9)
    # the offset's derivatives against central differences
    t = t0 + np.linspace(0.0, T, 401)[1:-1]
    h = 1e-6
    p, v, a = tk.offset(t)
    pp, vp, _ = tk.offset(t + h)
    pm, vm, _ = tk.offset(t - h)
    np.testing.assert_allclose((pp - pm) / (2 * h), v, rtol=0, atol=1e-7)
    np.testing.assert_allclose((vp - vm) / (2 * h), a, rtol=0, atol=1e-5)
    # the closed forms of the docstring (the class evaluates them as one matrix product)
    sc = np.clip((t - t0) / T, 0.0, 1.0)[:, None]
    h = 1 - 10 * sc**3 + 15 * sc**4 - 6 * sc**5
    g = T * (sc - 6 * sc**3 + 8 * sc**4 - 3 * sc**5)
    np.testing.assert_allclose(p, e_p * h + e_v * g, rtol=0, atol=1e-15)
    # C2 at both ends: the offset's acceleration is 0 at s = 0 and at s = 1, its
    # pose and velocity 0 at s = 1 (to rounding: the rows from t0 + T on are not
    # blended at all, above)
    p1, v1, a1 = tk.offset(np.array([t0, t0 + T]))
    np.testing.assert_allclose(a1, 0.0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(p1[1], 0.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(v1[1], 0.0, rtol=0, atol=1e-15)
    # from rest: the peak speed and acceleration the docstring gives
    rest = Takeover(0.0, [0.15, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0)
    _, v, a = rest.offset(np.linspace(0.0, 1.0, 100001))
    assert abs(np.abs(v[:, 0]).max() - 1.875 * 0.15) < 1e-6
    assert abs(np.abs(a[:, 0]).max() - 5.7735 * 0.15) < 1e-4


def test_takeover_needed_only_off_the_reference(traj):
    """
    Check that a take-over is needed only off the reference.

    Within TAKEOVER_DEVIATION of the reference (every coordinate), or with a blend
    time of 0, there is none.
    """
    w = traj.window(K0, 3)
    X = np.concatenate([w.y[0], w.ydot[0]])
    pos, vel = TAKEOVER_DEVIATION
    assert Takeover.needed(X, w, 0.0, 1.0) is None
    assert Takeover.needed(X + np.r_[0.9 * pos, 0, 0, 0, 0, 0.9 * vel], w, 0.0, 1.0) is None
    assert Takeover.needed(X + np.r_[0, 0, 1.1 * pos, 0, 0, 0], w, 0.0, 1.0) is not None
    assert Takeover.needed(X + np.r_[0, 0, 0, 1.1 * vel, 0, 0], w, 0.0, 1.0) is not None
    assert Takeover.needed(X + 1.0, w, 0.0, 0.0) is None


@pytest.mark.parametrize('bad', [-0.1, 61.0, math.nan, math.inf, 'soon', None])
def test_a_bad_takeover_time_is_refused(model, bad):
    with pytest.raises(ParameterError, match='takeover_time'):
        ControlLoop(model, DT, 'idc', takeover_time=bad)
    loop = ControlLoop(model, DT, 'idc', takeover_time=0.5)
    with pytest.raises(ParameterError, match='takeover_time'):
        loop.takeover_time = bad
    assert loop.takeover_time == 0.5                        # unchanged


def test_each_error_is_blended_out_within_its_acceleration_budget(traj):
    """
    Check that each error is blended out within its acceleration budget.

    The pose error is blended out over T_p = sqrt(H_PEAK |e_p|max /
    TAKEOVER_POSITION_ACCELERATION), the velocity error over T_v = G_PEAK |e_v|max /
    TAKEOVER_ACCELERATION (each >= TAKEOVER_MIN_TIME, <= takeover_time), the blend ends
    at T = max(T_p, T_v): its offset is e_p h(s_p) + e_v T_v g(s_v), each part's
    acceleration peaks at its budget. Checked against the closed forms and against
    finite differences (an independent check of the two time scales).
    """
    s = np.linspace(0.0, 1.0, 200001)
    assert abs(np.abs(-36 * s + 96 * s**2 - 60 * s**3).max() - G_PEAK) < 1e-4
    assert abs(np.abs(-60 * s + 180 * s**2 - 120 * s**3).max() - H_PEAK) < 1e-4
    T, t0 = 1.0, 2.0
    e_p, e_v = np.array([2e-3, -1e-3, 5e-3]), np.array([0.06, -0.03, 0.02])
    tk = Takeover(t0, e_p, e_v, T)
    Tp = math.sqrt(H_PEAK * 5e-3 / TAKEOVER_POSITION_ACCELERATION)
    Tv = G_PEAK * 0.06 / TAKEOVER_ACCELERATION
    assert 0.1 < Tv < Tp < T and tk.Tp == pytest.approx(Tp, rel=1e-12)
    assert tk.Tv == pytest.approx(Tv, rel=1e-12) and tk.T == tk.Tp
    t = t0 + np.linspace(0.0, T, 20001)
    p, v, a = tk.offset(t)
    sp = np.clip((t - t0) / Tp, 0.0, 1.0)[:, None]
    sv = np.clip((t - t0) / Tv, 0.0, 1.0)[:, None]
    h = 1 - 10 * sp**3 + 15 * sp**4 - 6 * sp**5
    g = Tv * (sv - 6 * sv**3 + 8 * sv**4 - 3 * sv**5)
    np.testing.assert_allclose(p, e_p * h + e_v * g, rtol=0, atol=1e-15)
    hh = 1e-6
    inner = t[1:-1]
    pp, vp, _ = tk.offset(inner + hh)
    pm, vm, _ = tk.offset(inner - hh)
    np.testing.assert_allclose((pp - pm) / (2 * hh), v[1:-1], rtol=0, atol=1e-8)
    np.testing.assert_allclose((vp - vm) / (2 * hh), a[1:-1], rtol=0, atol=1e-5)
    # each part's acceleration peaks at its budget; none of it after its time
    _, _, a_v = Takeover(t0, np.zeros(3), e_v, T).offset(t)
    assert abs(np.abs(a_v[:, 0]).max() - TAKEOVER_ACCELERATION) < 1e-3
    assert np.abs(a_v[t - t0 > Tv + 1e-9]).max() < 1e-12  # (to rounding: s_v clipped at 1)
    _, _, a_p = Takeover(t0, e_p, np.zeros(3), T).offset(t)
    assert abs(np.abs(a_p[:, 2]).max() - TAKEOVER_POSITION_ACCELERATION) < 1e-3
    # the start: the state's pose and velocity, the reference's acceleration; from
    # t0 + T on the reference's rows, bit for bit
    w = traj.window(K0, 10)
    b = tk.apply(w, t0, DT)
    np.testing.assert_allclose(b.y[0], w.y[0] + e_p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.ydot[0], w.ydot[0] + e_v, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(b.yddot[0], w.yddot[0])
    assert tk.apply(w, t0 + tk.T, DT) is w and not tk.over(t0 + tk.T - 1e-9)
    # small errors: the shortest time; large ones: never longer than takeover_time
    small = Takeover(t0, [1e-6, 0.0, 0.0], [1e-4, 0.0, 0.0], T)
    assert small.Tp == small.Tv == small.T == TAKEOVER_MIN_TIME
    assert Takeover(t0, [0.5, 0.0, 0.0], [5.0, 0.0, 0.0], T).T == T
    assert Takeover(t0, e_p, e_v, 0.01).T == 0.01
    # the 15 cm start keeps the whole second (it would need 1.04 s at the budget)
    start = Takeover(0.0, traj.initial_pose - w.y[0], -w.ydot[0], 1.0)
    assert start.Tp == 1.0 and 0.3 < start.Tv < 0.4  # (0.35 s: 0.18 m/s off)


# --------------------------------------------------------------- closed loop
def started_mid_motion(model, traj, strategy, takeover_time=1.0, n=1800, prepare=False,
                       restart_at=None, gap=0, idle=0):
    """
    Run the loop from sample K0 with the robot at rest at the trajectory's start.

    The robot at rest at the trajectory's start, the loop's first cycle at sample K0
    (1.04 s into the motion, 15 cm away). ``restart_at``: a cycle after which the
    feedback stops for ``gap`` periods (the plant coasts at zero torque, as it does
    after its command timeout), then the loop restarts. Returns (loop, error to the
    reference (n,) [m], error to the reference the law tracked (n,) [m], torques (n, 4)).
    ``idle``: the drives apply nothing for the first ``idle`` cycles (and report zero
    torque applied), as a plant before its first command does.
    """
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    loop = ControlLoop(model, DT, strategy, takeover_time=takeover_time, feedback_timeout=0.01)
    err, err_tracked, us = [], [], []
    prepared, skipped = None, 0
    for i in range(n):
        if restart_at is not None and i == restart_at:
            for _ in range(gap):                # no feedback, no command: the plant coasts
                plant.step(np.zeros(4))
            skipped, prepared = gap, None
        k = K0 + i + skipped
        t = (k - K0) * DT
        loop.note_feedback(t)
        q, qd = plant.encoders()
        window = traj.window(k, loop.next_horizon) if prepared is None else prepared
        X = loop.estimate(q, qd, guess=window.y[0])
        u = loop.step(X, window, u_applied=plant.last_applied if i else None, t=t)
        tracked = window.y[0] if loop.takeover is None else loop.takeover.apply(window, t, DT).y[0]
        err_tracked.append(np.linalg.norm(X[:2] - tracked[:2]))
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= model.torque_limit + 1e-9)
        plant.step(np.zeros(4) if i < idle else u)
        us.append(u)
        err.append(np.linalg.norm(plant.pose[:2] - traj.window(k + 1, 0).y[0][:2]))
        if prepare:
            prepared = traj.window(k + 1, loop.horizon)
            loop.prepare(prepared, t=t + DT)
    return loop, np.array(err), np.array(err_tracked), np.array(us)


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_a_controller_started_mid_motion_takes_over_gently(model, traj, strategy):
    """
    Check that a controller started mid-motion takes over gently.

    The first cycle 15 cm off the reference: with the default take-over (1 s) no
    torque reaches the limit (the largest is an eighth of it), the robot follows the
    blend within 2 um and is on the reference within 1 um from 1.1 s on. Without it
    (takeover_time 0) the laws close the gap at the limit: IDC and GPC saturate for
    hundreds of cycles.
    """
    loop, err, tracked, u = started_mid_motion(model, traj, strategy)
    lim = float(np.max(model.torque_limit))
    assert err[0] > 0.1 and loop.takeovers == 1 and loop.takeover is None
    assert np.abs(u).max() < lim / 8, np.abs(u).max()               # [N m]
    # the robot at rest, the reference at 0.2 m/s: brought up to speed over 0.35 s, it
    # lags by at most 7 mm more than at the start (13 mm over the whole second)
    assert err.max() < err[0] + 8e-3, (err.max(), err[0])           # [m]
    assert tracked.max() < 2e-6, tracked.max()                      # [m]
    assert err[1100:].max() < 1e-6, err[1100:].max()                # [m]
    _, err0, _, u0 = started_mid_motion(model, traj, strategy, takeover_time=0.0)
    assert err0[1500:].max() < 10e-6                                 # it too gets there
    saturated = int((np.abs(u0) >= lim - 1e-9).any(axis=1).sum())
    print(f'{strategy}: largest torque {np.abs(u).max():.2f} N m with the take-over, '
          f'{np.abs(u0).max():.2f} N m ({saturated} cycles at the limit) without')
    if strategy != 'smc':
        assert saturated > 100


def test_the_prepared_gpc_takes_over_as_the_full_steps(model, traj):
    """
    Check that the prepared GPC takes over as the full steps do.

    GPC's real-time iteration (prepare after each step, with the next row's time)
    during a take-over: the same motion as the full steps, to second order.
    """
    _, err_full, _, u_full = started_mid_motion(model, traj, 'gpc', n=1200)
    loop, err_prep, tracked, u_prep = started_mid_motion(model, traj, 'gpc', n=1200,
                                                         prepare=True)
    assert loop.prepared > 1100, loop.prepared
    assert np.abs(u_prep - u_full).max() < 1e-6, np.abs(u_prep - u_full).max()  # [N m]
    assert np.abs(err_prep - err_full).max() < 1e-10                             # [m]
    assert tracked.max() < 2e-6


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_a_restart_after_stale_feedback_takes_over_from_where_the_robot_is(
        model, traj, strategy):
    """
    Check that a restart after stale feedback takes over from where the robot is.

    Tracking, then 60 ms without feedback (the plant coasting at zero torque), then
    the feedback again: the law restarts and takes over from the state it finds,
    without a torque at the limit, and is back on the reference within 1 um after 1.1 s.
    """
    loop, err, tracked, u = started_mid_motion(model, traj, strategy, n=3000,
                                               restart_at=1500, gap=60)
    lim = float(np.max(model.torque_limit))
    assert loop.takeovers == 2
    assert err[1500] > 1e-4, err[1500]                       # the coast left it off
    assert np.abs(u[1500:]).max() < lim / 2, np.abs(u[1500:]).max()
    # the blend does not carry the robot on along its velocity error: it never gets much
    # farther off than the coast left it (1.9 mm; 2.5 mm at most; with the velocity error
    # blended out over the whole second, as until 2026-12-16, 10.3 mm), and the pose
    # error is blended out in a tenth of a second, not the whole one (0.12 s at the
    # budget: 29 um left 0.1 s after the restart; before, 1.8 mm)
    assert err[1500:].max() < 1.5 * err[1500], (err[1500:].max(), err[1500])
    assert err[1600] < 0.05 * err[1500], (err[1600], err[1500])
    assert tracked[1500:].max() < 2e-6, tracked[1500:].max()
    assert err[2600:].max() < 1e-6, err[2600:].max()


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_a_start_on_the_reference_is_not_a_takeover(model, traj, strategy):
    """
    Check that a start on the reference is not a take-over.

    Every offline and lockstep run starts on the reference: the take-over does not
    start, and the loop's torques equal those of a loop without take-overs, bit for bit.
    """
    def run(takeover_time):
        plant = Plant(model, dt=DT)
        plant.reset(traj.initial_pose)
        loop = ControlLoop(model, DT, strategy, initial_pose=traj.initial_pose,
                           takeover_time=takeover_time)
        out = []
        for k in range(1300):
            q, qd = plant.encoders()
            u = loop.step(loop.estimate(q, qd), traj.window(k, loop.next_horizon))
            plant.step(u)
            out.append(u)
        return loop, np.array(out)
    loop, u = run(1.0)
    _, u0 = run(0.0)
    assert loop.takeovers == 0
    np.testing.assert_array_equal(u, u0)


def test_a_switch_during_a_takeover_keeps_the_blend(model, traj):
    """
    Check that a switch during a take-over keeps the blend.

    A strategy switch while the take-over runs: the new law tracks the same blend
    (the take-over belongs to the loop, not to the law).
    """
    plant = Plant(model, dt=DT)
    plant.reset(traj.initial_pose)
    loop = ControlLoop(model, DT, 'idc')
    tracked = []
    for i in range(1300):
        if i == 300:
            loop.request({'strategy': 'smc'})
        q, qd = plant.encoders()
        w = traj.window(K0 + i, loop.next_horizon)
        X = loop.estimate(q, qd, guess=w.y[0])
        u = loop.step(X, w, u_applied=plant.last_applied if i else None)
        if i == 300:
            assert loop.strategy == 'smc' and loop.takeover is not None
        ref = w.y[0] if loop.takeover is None else loop.takeover.apply(w, i * DT, DT).y[0]
        tracked.append(np.linalg.norm(X[:2] - ref[:2]))
        plant.step(u)
    assert loop.takeovers == 1 and max(tracked) < 2e-6, max(tracked)
    assert loop.switches[0].bump < 1.0, loop.switches[0].bump       # [N m]


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_the_takeover_waits_for_drives_that_apply_nothing(model, traj, strategy):
    """
    Check that the take-over waits for drives that apply nothing.

    The drives apply (and report) zero torque for the first 300 cycles, as a plant
    does before the controller's commands reach it: the take-over starts again from
    each state meanwhile (the torque stays at the reference's feedforward), then runs
    as without the wait. Without that, the blend would run away from the robot at rest
    and the torque grow to the limit.
    """
    loop, err, tracked, u = started_mid_motion(model, traj, strategy, idle=300)
    assert loop.takeovers == 1 and loop.takeover_holds == 300, loop.takeover_holds  # 1..300
    assert np.abs(u).max() < float(np.max(model.torque_limit)) / 8, np.abs(u).max()
    assert tracked[300:].max() < 2e-6, tracked[300:].max()          # [m]
    assert err[1400:].max() < 1e-6, err[1400:].max()                # [m]
