"""
The per-cycle logic of the control loop, shared by ``sim.run`` and the ROS nodes.

No ROS here: plain floats and numpy arrays, times in seconds. The offline loop
(:func:`redpar_ros.sim.run`) and the controller node both run a
:class:`ControlLoop`, so a lockstep run over ROS does exactly what the offline
run does: same estimator, same controller, same reference window, same order.

* :class:`ControlLoop` -- state estimate from the encoders, the active control
  law, strategy and gain changes staged to the next cycle boundary (bumpless:
  the new law starts from the current state and the torque applied last),
  restart after stale feedback, the gap fallback (a state after skipped
  periods answered by IDC with its gains scaled to the gap), and the torque
  jump at every switch.
* :class:`PlantLoop` -- the plant's side: :class:`CommandHold`, the zero-order
  hold of the last valid command with its timeout (zero torque once the
  command is older than the timeout), :class:`StepSchedule`, the periods a
  real-time plant owes at a late tick, faults and the end of a run.
* :class:`Takeover` -- a law (re)started with the robot off the reference (a
  controller started mid-motion, or restarted after stale feedback) tracks a
  smooth blend from the state it finds onto the reference, instead of closing
  the whole gap at full torque.
* :class:`Watchdog`, :class:`CycleStats` -- ages and rate / compute-time
  statistics of a periodic loop, for diagnostics.
* :func:`reference_window`, :func:`shift_window` -- the reference window of
  sample ``k`` (with a hold before the start, and forward/backward looping),
  and a window re-sampled at a time offset (used when the feedback and the
  reference are not on the same sample grid, i.e. in real-time mode);
  :class:`WindowShifter`, the same re-sampling fast, for every cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from redpar_ros.controllers import (
    COMMON_PARAMS,
    CONTROLLERS,
    make_controller,
    ParameterError,
    ParamSpec,
)
from redpar_ros.controllers.base import check_floats, check_reference, check_torque, torque_bounds
from redpar_ros.estimation import EncoderStateEstimator
from redpar_ros.trajectory import ReferenceWindow

__all__ = ['ControlLoop', 'CommandHold', 'CycleStats', 'PlantLoop', 'StepSchedule',
           'SwitchRecord', 'Takeover', 'Watchdog', 'WindowShifter', 'check_takeover_time',
           'check_timeout', 'reference_window', 'shift_window']

#: Cycles after a switch before the new law counts as tracking steadily.
SWITCH_SETTLE = 50
#: Cycles over which the steady torque step of the new law is measured.
SWITCH_WINDOW = 200
#: A (re)started law takes over along a blend (:class:`Takeover`) when its first
#: state is further than this from the reference in any coordinate: (position
#: [m or rad], velocity [m/s or rad/s]), the scale of ``GPC.PREPARED_MAX_DEVIATION``.
#: Closer, it tracks the reference at once (every offline and lockstep run starts
#: on the reference, with the estimate within ~1e-15 m of it).
TAKEOVER_DEVIATION = (1e-4, 1e-2)
#: [m/s^2, or rad/s^2 for psi] The acceleration a take-over's blend spends on the
#: velocity error (:class:`Takeover`), about twice the default trajectory's
#: largest (1.2 m/s^2): the robot at rest under the reference (0.18 m/s in its
#: largest coordinate) is brought up to speed over 0.35 s (2.41 N m at most; 2.36
#: with the whole second), one 0.06 m/s off after a stall over 0.12 s.
TAKEOVER_ACCELERATION = 2.0
#: [m/s^2, or rad/s^2 for psi] The acceleration a take-over's blend spends on the
#: pose error (:class:`Takeover`), two thirds of the default trajectory's largest
#: (1.2 m/s^2): the robot at rest 15 cm off the reference keeps the whole second of
#: the default ``takeover_time`` (it would need 1.04 s), one 1.9 mm off after a stall
#: is blended onto it over 0.12 s.
TAKEOVER_POSITION_ACCELERATION = 0.8
#: [s] The shortest time a take-over blends an error out over.
TAKEOVER_MIN_TIME = 0.02
#: max over s in [0, 1] of |g"(s)| = |-36 s + 96 s^2 - 60 s^3| (at s = 0.2427):
#: the blend's peak acceleration for a velocity error is G_PEAK |e_v| / T_v.
G_PEAK = 3.9402
#: max over s in [0, 1] of |h"(s)| = |-60 s + 180 s^2 - 120 s^3| = 10 / sqrt(3) (at
#: s = 0.2113): the blend's peak acceleration for a pose error is H_PEAK |e_p| / T_p^2.
H_PEAK = 10.0 / math.sqrt(3.0)
#: Default blend time [s] of a take-over (the controller's ``takeover_time``).
TAKEOVER_TIME = 1.0
#: The controller's ``takeover_time`` [s]: its default and range (0: no take-over).
TAKEOVER_SPEC = ParamSpec(TAKEOVER_TIME, 'longest blend time of a take-over [s] (0: none)',
                          lo=0.0, hi=60.0)
#: A state more than this many periods after the last one answered came after
#: skipped periods (the drives held the last torque over them): the gap fallback
#: of :class:`ControlLoop` answers it.
GAP_PERIODS = 1.5
#: Arguments of the plant's side (:class:`StepSchedule`, :class:`PlantLoop`).
PERIOD_SPEC = ParamSpec(None, 'sampling period [s]', lo=0.0, lo_open=True)
MAX_CATCH_UP_SPEC = ParamSpec(None, 'most periods one late tick takes', lo=1, integer=True)
STEPS_SPEC = ParamSpec(0, 'steps after which the plant stops (0: never)', lo=0, integer=True)


# --------------------------------------------------------------------------- reference
def reference_window(traj, k, n, loop=False):
    """
    Return the reference window of sample ``k`` with ``n`` preview samples (``n + 1`` rows).

    Parameters
    ----------
    traj : Trajectory
        The trajectory to sample.
    k : int
        Sample index; negative before the start (the start pose is held, the
        trajectory starts at rest), past the end the final pose is held.
    n : int
        Preview length, >= 0.
    loop : bool
        Repeat: play the trajectory forward, then backward (time reversed,
        velocities negated), and so on. It starts and ends at rest, so the
        repeated motion stays smooth even when the path is open.

    Returns
    -------
    ReferenceWindow
        ``traj.window(k, n)`` itself for ``k >= 0`` without looping.

    """
    if k >= 0 and not loop:
        return traj.window(k, n)
    rows = np.arange(k, k + n + 1)
    m = np.maximum(rows, 0)
    N = traj.n_samples
    sign = np.ones(len(m))
    if loop and N > 1:
        period = 2 * (N - 1)
        r = m % period
        back = r >= N
        idx = np.where(back, period - r, r)
        sign[back] = -1.0
    else:
        idx = np.minimum(m, N - 1)
    return ReferenceWindow(rows * traj.dt, traj.positions[idx],
                           traj.velocities[idx] * sign[:, None], traj.accelerations[idx])


def shift_window(window, offset, dt):
    """
    Return the window re-sampled at ``offset`` [s] after its row 0, rows ``dt`` apart.

    Whole periods of ``offset`` drop leading rows; the remaining fraction
    ``tau`` is a Taylor step on each row with the jerk ``j`` estimated from
    the next row's acceleration: ``y + tau ydot + tau^2/2 yddot + tau^3/6 j``,
    ``ydot + tau yddot + tau^2/2 j``, ``yddot + tau j`` (the last row: j = 0).
    An offset of 0 returns the window unchanged (bit for bit), so lockstep runs
    are not touched.

    Parameters
    ----------
    window : ReferenceWindow
        Rows ``dt`` apart.
    offset : float [s]
        Time of the wanted row 0 minus the time of ``window``'s row 0; a
        negative offset (the reference is newer) is extrapolated backwards.
    dt : float [s]
        Time between two rows of ``window``.

    Returns
    -------
    ReferenceWindow or None
        The remaining rows, or None when ``offset`` is past the last row (the
        reference is stale).

    """
    if offset == 0.0:
        return window
    n = len(window.t)
    j = max(int(math.floor(offset / dt + 1e-6)), 0)
    if j >= n:
        return None
    tau = offset - j * dt
    y, yd, ydd = window.y[j:], window.ydot[j:], window.yddot[j:]
    slope = np.zeros_like(ydd)
    slope[:-1] = np.diff(ydd, axis=0) / dt
    t2, t3 = 0.5 * tau * tau, tau * tau * tau / 6.0
    return ReferenceWindow(window.t[j:] + tau, y + tau * yd + t2 * ydd + t3 * slope,
                           yd + tau * ydd + t2 * slope, ydd + tau * slope)


class WindowShifter:
    """
    :func:`shift_window` of one window, fast, for a controller re-sampling it every cycle.

    The rows and the jerk estimate are stacked once, ``Z = [y, ydot, yddot, j]``
    (n, 12), and each shift is one product ``Z[j0:j0 + rows] @ T(tau)`` with the
    (12, 9) Taylor matrix of the fraction ``tau`` (cached): ~5 us where
    :func:`shift_window` takes 20-40 us (two dozen small numpy operations).
    The values equal :func:`shift_window`'s to rounding (a few 1e-16
    relative; the sums may be ordered differently); offset 0 returns the
    window itself, bit for bit.

    Parameters
    ----------
    window : ReferenceWindow
        Rows ``dt`` apart.
    dt : float [s]

    """

    _CACHE = 64  # Taylor matrices kept (one per distinct fraction; usually one per run)

    def __init__(self, window, dt):
        self.window, self.dt = window, float(dt)
        ydd = window.yddot
        slope = np.zeros_like(ydd)
        slope[:-1] = np.diff(ydd, axis=0) / dt
        self.z = np.hstack([window.y, window.ydot, ydd, slope])
        self.n = len(window.t)
        self._taylor = {}

    def _matrix(self, tau):
        m = self._taylor.get(tau)
        if m is None:
            if len(self._taylor) >= self._CACHE:
                self._taylor.clear()
            t2, t3 = 0.5 * tau * tau, tau * tau * tau / 6.0
            eye = np.eye(3)
            m = np.zeros((12, 9))
            for row, coefs in enumerate(((1.0, 0.0, 0.0), (tau, 1.0, 0.0), (t2, tau, 1.0),
                                         (t3, t2, tau))):
                for col, c in enumerate(coefs):
                    if c:
                        m[3 * row:3 * row + 3, 3 * col:3 * col + 3] = c * eye
            self._taylor[tau] = m
        return m

    def at(self, offset, rows=None):
        """
        Return the window at ``offset`` [s] after its row 0 (as :func:`shift_window`).

        ``rows``: at most this many rows (all that remain by default). None
        when ``offset`` is past the last row.
        """
        if offset == 0.0:
            return self.window
        dt = self.dt
        j = max(int(math.floor(offset / dt + 1e-6)), 0)
        return self._at(j, offset - j * dt, rows)

    def at_ns(self, offset_ns, dt_ns, rows=None):
        """
        :meth:`at` for an offset of ``offset_ns`` [ns] on a period of ``dt_ns`` [ns].

        The row index and the fraction come from the integers, so that every
        offset with the same fraction of a period uses the very same Taylor
        matrix: the windows of consecutive stamps then share their rows bit
        for bit, also across messages (what a law's caches compare).
        """
        if offset_ns == 0:
            return self.window
        j = max(offset_ns // dt_ns, 0)
        return self._at(j, (offset_ns - j * dt_ns) * 1e-9, rows)

    def _at(self, j, tau, rows):
        if j >= self.n:
            return None
        end = self.n if rows is None else min(self.n, j + max(int(rows), 1))
        out = self.z[j:end] @ self._matrix(tau)
        return ReferenceWindow(self.window.t[j:end] + tau, out[:, 0:3], out[:, 3:6],
                               out[:, 6:9])


def _fit_window(window, rows):
    """
    Return the first ``rows`` rows of ``window`` and whether it has fewer (then as it is).

    A short window goes to the law unchanged: each law extends a short preview
    its own way (IDC and SMC hold the last row; GPC extrapolates).
    """
    n = len(window.t)
    if n <= rows:
        return window, n < rows
    return ReferenceWindow(window.t[:rows], window.y[:rows], window.ydot[:rows],
                           window.yddot[:rows]), False


# --------------------------------------------------------------------------- take-over
def check_takeover_time(value):
    """
    Return ``value`` as a take-over's blend time [s] (:data:`TAKEOVER_SPEC`).

    ParameterError otherwise (not a number, not finite, outside [0, 60]).
    """
    return TAKEOVER_SPEC.validate('takeover_time', value)


def check_timeout(name, value):
    """
    Return ``value`` as a timeout [s]: a number > 0, ``inf`` for none.

    ParameterError naming ``name`` otherwise (not a number, a bool, NaN, 0 or negative).
    """
    if (isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating))
            or not value > 0):   # (NaN fails the comparison)
        raise ParameterError(f'{name} must be a time > 0 s (inf: none), got {value!r}')
    return float(value)


class Takeover:
    """
    The reference of a law that takes over a robot off the reference: a blend onto it.

    At the take-over (time ``t0`` [s]) the state X (6,) differs from the
    reference's row 0 by ``e_p = X[:3] - y(t0)`` [m, m, rad] and ``e_v = X[3:] -
    ydot(t0)`` [m/s, m/s, rad/s]. Until ``t0 + T`` the law tracks

        y_b(t) = y(t) + e_p h(s) + e_v T_v g(s_v),   s = (t - t0) / T_p,  s_v = (t - t0) / T_v,

    with the quintic Hermite blends ``h(s) = 1 - 10 s^3 + 15 s^4 - 6 s^5`` and
    ``g(s) = s - 6 s^3 + 8 s^4 - 3 s^5`` (``ydot_b``, ``yddot_b``: their time
    derivatives added to the reference's; s and s_v clipped to [0, 1]). At
    ``t0`` the blended reference has the state's pose and velocity and the
    reference's acceleration, so the first torque is the reference's
    feedforward with no feedback kick; at ``s = s_v = 1`` h, g and their first
    two derivatives vanish: it joins the reference with its pose, velocity and
    acceleration, and rows from ``t0 + T``, ``T = max(T_p, T_v)``, on are the
    reference's, bit for bit. From rest, the offset's peak speed is 1.875
    ``|e_p| / T_p`` and its peak acceleration :data:`H_PEAK` ``|e_p| / T_p^2``
    (15 cm in 1 s: 0.28 m/s, 0.87 m/s^2, on top of the reference's).

    Each error is blended out over the shortest time in which its part of the
    blend's acceleration stays within a budget, at least
    :data:`TAKEOVER_MIN_TIME` and at most ``duration`` (``takeover_time``): the
    pose error over ``T_p`` within :data:`TAKEOVER_POSITION_ACCELERATION` (the
    largest coordinate of ``H_PEAK |e_p| / T_p^2``), the velocity error over
    ``T_v`` within :data:`TAKEOVER_ACCELERATION` (of :data:`G_PEAK` ``|e_v| /
    T_v``). The blend carries the robot on along its velocity error for a while:
    ``e_v T_v g`` peaks at 0.1975 ``|e_v| T_v`` (s_v = 1/3). Over the whole
    ``duration`` (until 2026-12-16, both errors) that was the largest error of a
    recovery: after 60 ms without feedback in the motion (the drives at zero
    torque after their timeout, 1.9 mm and ~0.06 m/s off) the robot drifted
    10.3 mm away before the blend brought it back; and a small pose error took
    the whole second to go (1.9 mm: 0.12 s now). A large one keeps it: 15 cm
    needs 1.04 s at the budget.

    Parameters
    ----------
    t0 : float [s]
        Time of the state that starts it, on the loop's time axis.
    e_p, e_v : (3,) array_like
        Pose [m, m, rad] and velocity [m/s, m/s, rad/s] of the state minus the reference's.
    duration : float [s]
        The longest the blend takes (``takeover_time``), > 0.

    Attributes
    ----------
    T, Tp, Tv : float [s]
        The blend's time, ``max(Tp, Tv)``, the pose error's and the velocity error's.

    """

    def __init__(self, t0, e_p, e_v, duration):
        self.t0, longest = float(t0), float(duration)
        self.e_p = np.array(e_p, float)
        self.e_v = np.array(e_v, float)
        need_p = math.sqrt(H_PEAK * float(np.max(np.abs(self.e_p)))
                           / TAKEOVER_POSITION_ACCELERATION)
        need_v = G_PEAK * float(np.max(np.abs(self.e_v))) / TAKEOVER_ACCELERATION
        self.Tp = Tp = min(longest, max(need_p, TAKEOVER_MIN_TIME))
        self.Tv = Tv = min(longest, max(need_v, TAKEOVER_MIN_TIME))
        self.T = max(Tp, Tv)
        # columns h, T_v g, h', (T_v g)', h'', (T_v g)'' of the two time scales
        self._scaled_h = self._BASIS[:, 0::2] * np.array([1.0, 1.0 / Tp, 1.0 / (Tp * Tp)])
        self._scaled_g = self._BASIS[:, 1::2] * np.array([Tv, 1.0, 1.0 / Tv])

    @classmethod
    def needed(cls, X, window, t, duration):
        """
        Return the take-over of state X (6,) at ``t`` [s] against ``window``'s row 0, or None.

        None when ``duration`` is 0 or X is within :data:`TAKEOVER_DEVIATION` of
        the reference in every coordinate. ValueError for an X or a row 0 that
        is not finite (a blend from it would never end).
        """
        if not duration > 0.0:
            return None
        x = check_floats(X, 6, 'X')                  # (ValueError naming what is wrong)
        (y0,), (v0,), _ = check_reference(window, 1)
        e_p = np.array(x[:3]) - y0
        e_v = np.array(x[3:]) - v0
        if (float(np.max(np.abs(e_p))) <= TAKEOVER_DEVIATION[0]
                and float(np.max(np.abs(e_v))) <= TAKEOVER_DEVIATION[1]):
            return None
        return cls(t, e_p, e_v, duration)

    def over(self, t):
        """Return True from ``t0 + T`` on (the reference is tracked as it is)."""
        return t - self.t0 >= self.T

    def left(self, t):
        """Seconds of the blend left at ``t`` [s] (0 when over)."""
        return max(self.T - (t - self.t0), 0.0)

    #: Coefficients of s^0..s^5 (rows) of h, g/T, T h', g', T^2 h'', T g'' (columns).
    _BASIS = np.array([
        [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, -60.0, -36.0],
        [0.0, 0.0, -30.0, -18.0, 180.0, 96.0],
        [-10.0, -6.0, 60.0, 32.0, -120.0, -60.0],
        [15.0, 8.0, -30.0, -15.0, 0.0, 0.0],
        [-6.0, -3.0, 0.0, 0.0, 0.0, 0.0]])

    def offset(self, t):
        """
        Return the blend's offset at ``t`` (n,) [s]: (n, 3) pose, velocity, acceleration.

        (Each a (n, 3) array: ``e_p h(s) + e_v T_v g(s_v)``, its first and its
        second time derivative; s and s_v clipped to [0, 1].)
        """
        dt = np.asarray(t, float) - self.t0
        h = self._powers(dt / self.Tp) @ self._scaled_h   # (n, 3): h, h', h''
        g = self._powers(dt / self.Tv) @ self._scaled_g   # (n, 3): T_v g, g', g'' / T_v
        out = h[:, :, None] * self.e_p + g[:, :, None] * self.e_v  # (n, 3 derivatives, 3)
        return out[:, 0], out[:, 1], out[:, 2]

    @staticmethod
    def _powers(s):
        """(n, 6): s^0..s^5 of s (n,) clipped to [0, 1]."""
        s = np.clip(s, 0.0, 1.0)
        powers = np.cumprod(np.broadcast_to(s[:, None], (len(s), 6)), axis=1)
        return np.concatenate([np.ones((len(s), 1)), powers[:, :5]], axis=1)

    def apply(self, window, t, dt):
        """
        ``window`` (row 0 at ``t`` [s], rows ``dt`` [s] apart) with the blend added.

        Returns the window itself when the blend is over for every row. (The rows'
        times are taken from ``t`` and ``dt``, not from ``window.t``: a real-time
        window is stamped in seconds since the epoch, whose differences carry
        only ~0.2 us of resolution.)
        """
        times = t + dt * np.arange(len(window.t))
        rows = int(np.searchsorted(times - self.t0, self.T, side='left'))
        if rows == 0:
            return window
        dy, dyd, dydd = self.offset(times[:rows])
        y, yd, ydd = window.y.copy(), window.ydot.copy(), window.yddot.copy()
        y[:rows] += dy
        yd[:rows] += dyd
        ydd[:rows] += dydd
        return ReferenceWindow(window.t, y, yd, ydd)


# --------------------------------------------------------------------------- timing
class Watchdog:
    """
    Age of the last event on a monotonic clock, against a timeout [s].

    ``timeout``: > 0, ``inf`` for none (:func:`check_timeout`; ParameterError
    naming ``name`` otherwise, also when set later).
    """

    def __init__(self, timeout, name='timeout'):
        self.name = name
        self.timeout = timeout
        self.last = None

    @property
    def timeout(self):
        """Timeout [s] (> 0; inf: none)."""
        return self._timeout

    @timeout.setter
    def timeout(self, value):
        self._timeout = check_timeout(self.name, value)

    def feed(self, now):
        """Record that an event happened at ``now`` [s]."""
        self.last = float(now)

    def age(self, now):
        """Seconds since the last event (inf before the first)."""
        return math.inf if self.last is None else float(now) - self.last

    def expired(self, now):
        """Return True when no event came within the timeout (or none ever)."""
        return self.age(now) > self._timeout


class CycleStats:
    """
    Rate, compute time and late cycles of a periodic loop over a window.

    Parameters
    ----------
    period : float [s]
        Nominal period.
    late_factor : float
        A cycle is late when it starts more than ``late_factor`` periods after
        the previous one, or its work takes longer than one period.

    """

    def __init__(self, period, late_factor=1.5):
        self.period = float(period)
        self.late_factor = float(late_factor)
        self.cycles = 0
        self.late = 0
        self._window_start = None
        self._window_cycles = 0
        self._window_late = 0
        self._work = []
        self._last = None

    def start(self, now):
        """Record that a cycle starts at ``now`` [s]."""
        if self._last is not None and now - self._last > self.late_factor * self.period:
            self._late()
        if self._window_start is None:
            self._window_start = now
        self._last = now
        self.cycles += 1
        self._window_cycles += 1

    def work(self, seconds):
        """Record that the cycle's work took ``seconds``."""
        self._work.append(seconds)
        if seconds > self.period:
            self._late()

    def _late(self):
        self.late += 1
        self._window_late += 1

    def snapshot(self, now):
        """
        Return the statistics since the last snapshot, and totals; start a new window.

        Returns
        -------
        dict
            ``rate_hz``, ``compute_median_s``, ``compute_max_s``, ``late``
            (in the window), ``late_total``, ``cycles_total``.

        """
        span = None if self._window_start is None else now - self._window_start
        work = np.array(self._work) if self._work else np.zeros(1)
        out = {'rate_hz': (self._window_cycles / span) if span else 0.0,
               'compute_median_s': float(np.median(work)), 'compute_max_s': float(work.max()),
               'late': self._window_late, 'late_total': self.late, 'cycles_total': self.cycles}
        self._window_start = now
        self._window_cycles = self._window_late = 0
        self._work = []
        return out


#: Weight of a new cycle time in a law's running estimate of it (an EWMA, :class:`LawTimes`).
LAW_TIME_GAIN = 0.1
#: Factor of the laws' estimates at each cycle the gap fallback answers: a law the
#: estimate keeps out (a slow minute) is tried again once it has decayed.
LAW_TIME_DECAY = 0.98


class LawTimes:
    """
    A real-time controller's estimate of each law's cycle time, and its deadline.

    The gap fallback's second trigger (:class:`ControlLoop`, ``late``): at the
    start of a cycle, the state's answer would come after the period it is for
    has begun when ``now`` plus the cycle time expected of the law exceeds the
    state's stamp plus a period; the drives would then apply it a period late.
    The estimate of each key (the controller node: ``(strategy, prepared)``) is
    an EWMA of the cycle times measured (from the check to the command handed
    on) with weight :data:`LAW_TIME_GAIN`; a cycle the fallback answered
    multiplies every estimate by :data:`LAW_TIME_DECAY` instead. Times in one
    unit throughout (the node: ns; ``redpar-sim``'s answer times: s).

    Attributes
    ----------
    times : dict
        key -> the estimate; a key not yet measured counts as 0 (in time).

    """

    def __init__(self, gain=LAW_TIME_GAIN, decay=LAW_TIME_DECAY):
        self.gain, self.decay = float(gain), float(decay)
        self.times = {}

    def late(self, now, stamp, period, key):
        """
        Return whether the law under ``key``, starting at ``now``, would answer late.

        True when the law under ``key``, starting at ``now``, would answer the state
        stamped ``stamp`` after ``stamp + period``.
        """
        return now + self.times.get(key, 0.0) > stamp + period

    def learn(self, key, cycle, fallback=False):
        """
        Learn a cycle of ``cycle`` (time) by the law under ``key``.

        With ``fallback`` the fallback answered it: every estimate decays instead.
        """
        if fallback:
            for k in self.times:
                self.times[k] *= self.decay
        else:
            old = self.times.get(key, float(cycle))
            self.times[key] = old + self.gain * (cycle - old)


MAX_CATCH_UP = 1.0
"""[s] The longest time a late plant tick catches up (:class:`StepSchedule`).

A drive does not stop while its computer is late: a plant that owes periods
takes every one of them, each with the torque its drives held at that time
(:meth:`PlantLoop.tick`), so that the robot moves on with the reference's time
line. Only a longer stall (a debugger, a suspended VM) skips the rest. Until
2026-12-16 the limit was 10 periods: a stall of the plant's process froze the
robot while the reference moved on (0.2 m/s x 42 ms = 8 mm), and every law then
tracked at millimetres for the take-over's second (composed GPC: 1.1-3.8 mm RMS
in 3 of 6 runs with one or two stalls of ~50 ms, 0.03-0.08 um in the others).
"""


class StepSchedule:
    """
    How many periods a real-time plant owes at each tick of its timer.

    The plant's physics must keep pace with the wall clock: when a tick comes
    late it takes the periods it owes (with the held command), up to
    ``max_catch_up``; beyond that it skips the rest (counted in
    :attr:`skipped`) and its time line moves on.

    Parameters
    ----------
    dt : float [s]
        > 0.
    max_catch_up : int or None
        Periods, >= 1; None: :data:`MAX_CATCH_UP` seconds' worth.

    Raises
    ------
    ParameterError
        Naming the argument out of its range.

    """

    def __init__(self, dt, max_catch_up=None):
        self.dt = PERIOD_SPEC.validate('dt', dt)
        self.max_catch_up = (max(round(MAX_CATCH_UP / self.dt), 1) if max_catch_up is None
                             else MAX_CATCH_UP_SPEC.validate('max_catch_up', max_catch_up))
        self.start = None
        self.steps = 0
        self.skipped = 0

    def due(self, now):
        """
        Return the steps to take at ``now`` [s] (monotonic).

        0 at the first call, which starts.
        """
        if self.start is None:
            self.start = float(now)
            return 0
        owed = int(math.floor((now - self.start) / self.dt + 1e-6)) - self.steps
        if owed > self.max_catch_up:
            self.skipped += owed - self.max_catch_up
            self.start += (owed - self.max_catch_up) * self.dt
            owed = self.max_catch_up
        n = max(owed, 0)
        self.steps += n
        return n

    @property
    def offset(self):
        """Skipped time [s]: the plant's time line lags the first tick by this."""
        return self.skipped * self.dt


class CommandHold:
    """
    Zero-order hold of the last valid torque command, with a timeout.

    Parameters
    ----------
    timeout : float [s]
        A command older than this is no longer applied: zero torque (> 0; inf: none).
    size : int
        Number of drives.

    """

    def __init__(self, timeout, size=4):
        self.watchdog = Watchdog(timeout, 'timeout')
        self.size = int(size)
        self.u = np.zeros(self.size)
        self.timeouts = 0
        self._state = 'waiting'

    @property
    def timeout(self):
        """Timeout [s]."""
        return self.watchdog.timeout

    @timeout.setter
    def timeout(self, value):
        self.watchdog.timeout = value  # (validated: ParameterError)

    def accept(self, torque, now):
        """Hold ``torque`` (4,) [N m], valid from ``now`` [s]."""
        self.u = np.asarray(torque, float)
        self.watchdog.feed(now)

    def torque(self, now):
        """
        Torque to apply at ``now`` and the state: ``ok``, ``waiting`` or ``timeout``.

        ``waiting``: no command yet; ``timeout``: the last one is older than
        the timeout. In both cases the torque is zero.
        """
        if self.watchdog.last is None:
            state = 'waiting'
        elif self.watchdog.expired(now):
            state = 'timeout'
        else:
            state = 'ok'
        if state == 'timeout' and self._state != 'timeout':
            self.timeouts += 1
        self._state = state
        return (self.u if state == 'ok' else np.zeros(self.size)), state


class PlantLoop:
    """
    The plant's side of the loop: zero-order hold with timeout, catch-up, faults, end.

    Parameters
    ----------
    plant : redpar_ros.plant.Plant
        Reset to its initial state.
    timeout : float [s]
        Command timeout (:class:`CommandHold`), > 0 (inf: none).
    steps : int
        Stop after this many steps (0: never), >= 0.
    max_catch_up : int or None
        See :class:`StepSchedule` (None: :data:`MAX_CATCH_UP` seconds' worth).

    Raises
    ------
    ParameterError
        Naming the argument out of its range (before anything is set up).

    Attributes
    ----------
    k : int
        Steps taken.
    applied : (4,) ndarray [N m]
        Torque applied over the last period.
    state : str
        The hold's state at the last step: ``waiting``, ``ok`` or ``timeout``.
    fault : str
        Why the plant stopped ("" while it runs), e.g. it left the workspace.

    """

    def __init__(self, plant, timeout, steps=0, max_catch_up=None):
        steps = STEPS_SPEC.validate('steps', steps)
        self.hold = CommandHold(timeout)
        self.schedule = StepSchedule(plant.dt, max_catch_up)
        self.plant = plant
        self.steps = steps
        self.k = 0
        self.applied = np.zeros(4)
        self.saturated = 0
        self.state = 'waiting'
        self.fault = ''
        self.prepared = None  # (torque, plant steps, after the step, after ``after``, result)
        self.prepared_result = None
        self.prepared_used = 0

    @property
    def done(self):
        """Return True once ``steps`` steps are taken (or the plant stopped on a fault)."""
        return bool(self.fault) or (self.steps > 0 and self.k >= self.steps)

    def advance(self, torque):
        """
        One step with ``torque`` (4,) [N m]; False when stopped (fault or done).

        Raises PlantError (ValueError) for a non-finite or wrongly sized torque,
        which is not applied; leaving the workspace stops the plant (:attr:`fault`).
        """
        if self.done:
            return False
        self.plant.saturate(torque)  # a bad command raises here, before anything happens
        try:
            res = self.plant.step(torque)
        except ValueError as exc:  # PlantError: the plant left the workspace
            self.fault = str(exc)
            return False
        self.k += 1
        self.applied = res.applied
        self.saturated += bool(res.saturated.any())
        return True

    def _snapshot(self):
        return self.plant.snapshot(), self.k, self.applied, self.saturated, self.fault

    def _restore(self, snap):
        plant, self.k, self.applied, self.saturated, self.fault = snap
        self.plant.restore(plant)

    def prepare(self, torque, after=None):
        """
        Compute the next tick's step with ``torque`` (4,) [N m] now, ahead of the tick.

        For a real-time plant whose command (the answer to its last state)
        arrives before its next tick: the tick then installs this step instead
        of computing it, so that the new state can be sent at once (the step's
        0.1-0.3 ms of Python are taken off the path from the tick to the
        state). Nothing visible changes until then: the step is taken and
        undone (:meth:`Plant.snapshot`). The tick's result is bit for bit what
        it computes without ``prepare``: the prepared step is used only for
        the tick's first step, when the hold gives this very command there
        (the same array ``torque``, state ``ok``) and nothing stepped in
        between; otherwise the tick computes as usual. A newer command before
        the tick is simply prepared again (or not: then the tick computes).

        ``after()``, called right after the prepared step (the sensors read and
        encoded, say), is part of what is undone and installed; what it
        returns is :attr:`prepared_result` after a tick that took exactly this
        one step (None otherwise: the caller then reads the state itself).

        Returns True when a step was prepared; False when the loop is done or
        the step would fault (the tick then takes it and finds the fault).
        Raises PlantError for a non-finite or wrongly sized torque.
        """
        self.prepared = None
        if self.done:
            return False
        before = self._snapshot()
        try:
            if not self.advance(torque):
                return False
            mid = self._snapshot()
            result = after() if after is not None else None
            end = self._snapshot()
        finally:
            self._restore(before)
        self.prepared = (torque, self.plant.steps, mid, end, result)
        return True

    def tick(self, now):
        """
        Real time: take the steps owed at ``now`` [s] with the held command.

        Each step owed takes the torque the hold gives at its own time, ``now``
        less a period for each step after it: a tick that catches up more than
        the command timeout applies the last command until it timed out and
        zero torque after, as the drives would have.

        A step made ready by :meth:`prepare` is installed instead of computed
        when it is still valid (see there); :attr:`prepared_result` is then its
        ``after()`` result when it was the tick's only step, else None.

        Returns
        -------
        bool
            True when the command timed out in this tick (zero torque from now on).

        """
        entered = False
        prepared, self.prepared, self.prepared_result = self.prepared, None, None
        n = self.schedule.due(now)
        for i in range(n):
            u, state = self.hold.torque(now - (n - 1 - i) * self.plant.dt)
            entered |= state == 'timeout' and self.state != 'timeout'
            self.state = state
            if (i == 0 and prepared is not None and prepared[0] is u and state == 'ok'
                    and prepared[1] == self.plant.steps and not self.done):
                self._restore(prepared[3] if n == 1 else prepared[2])
                self.prepared_result = prepared[4] if n == 1 else None
                self.prepared_used += 1
                continue
            self.advance(u)
        return entered


# --------------------------------------------------------------------------- control
@dataclass
class SwitchRecord:
    """
    One strategy switch and the torque discontinuity it caused.

    Attributes
    ----------
    cycle : int
        Cycle of the first step of the new law.
    source, target : str
    bump : float [N m]
        max_i |u_new,i(k) - u_old,i(k)|: what the new law commands at the switch
        cycle against what the old one would have commanded in the same cycle
        (the old law is stepped once more for this), i.e. the step the switch
        itself adds; nan for a switch before the first cycle.
    jump : float [N m]
        max_i |u_i(k) - u_i(k-1)| across the switch (includes the torque's own
        change along the path).
    steady : float [N m] or None
        Largest per-cycle torque step of the new law in steady tracking
        (cycles ``SWITCH_SETTLE`` .. ``SWITCH_SETTLE + SWITCH_WINDOW`` after the
        switch), the scale to judge the bump by; None until measured.

    """

    cycle: int
    source: str
    target: str
    bump: float = math.nan
    jump: float = math.nan
    steady: float | None = None

    @property
    def ratio(self):
        """Return bump / steady (None until measured)."""
        if self.steady is None:
            return None
        return self.bump / self.steady if self.steady > 0 else math.inf


class ControlLoop:
    """
    Estimator, control law and switching of one control loop, per cycle.

    Each cycle: ``X = estimate(q, qdot)`` (or the true state), then
    ``u = step(X, window)``. The first step calls ``ctrl.reset(X)``; staged
    changes (:meth:`request`) are applied at the start of a step, i.e. at a
    cycle boundary. A new strategy starts bumpless, from where the old one
    leaves the loop: ``reset(X(k-1), u(k-1))``, the state of the previous cycle
    and the torque applied since (so that a law with memory, SMC's
    perturbation estimate or GPC's last input, predicts the current cycle
    right), then ``step(X(k))``; changed gains of the running law are followed
    by the same reset. After stale feedback the law restarts cold from the
    state it finds, ``reset(X(k))``, as at the first cycle. A first or restarted
    step whose state is off the reference (:data:`TAKEOVER_DEVIATION`) starts a
    :class:`Takeover`: for ``takeover_time`` the law tracks a blend from that
    state onto the reference (every law, through switches), instead of closing
    the gap at once with the torque it takes. While the drives report exactly
    zero torque applied against a command that was not (they do not apply this
    loop's commands yet), the take-over starts again from each state.

    **Gap fallback.** The paper's laws are designed for one period between a
    state and the next, with the torque applied over the period after the
    state: SMC's perturbation estimate (26) and GPC's prediction compare the
    state with a one-period prediction, SMC's law (25) and GPC's plan reach
    the next samples' reference with that torque, and IDC's gains are stable
    only while K_D T < 2 for a torque held T. A real-time loop that skips
    periods (the plant or the controller late: the drives hold the last
    torque over them), or answers after the period has begun (``late``: the
    torque comes a period late), breaks that. Offline (``redpar-sim --stall
    1500:100:10``: the controller answers every 10th state for 0.1 s) every law
    drives the robot at the torque limit, GPC / SMC / IDC 4.7 / 5.1 / 1.1 mm off
    the path, and SMC with 2 % of the states missed at random tracks at 47 um
    RMS. With ``gap_fallback`` (the default), a state whose time ``t`` is more
    than :data:`GAP_PERIODS` periods after the last one answered, or one told
    ``late``, is answered by IDC (:meth:`IDC.held_step`: its gains scaled to
    the gap; the take-over's blend tracked if one runs), and the active law
    resumes from that cycle, bumpless as at a switch: in :meth:`prepare` when
    the fallback's torque came in time (:meth:`Controller.resume`, so that the
    law can prepare its next step), else at the next step, ``reset(X, u)``
    with the torque the drives report. The same stall then costs every law
    10-12 um at 1.42 N m. Steps without a gap (every offline and lockstep run:
    ``t`` one period apart) are the law's, bit for bit.

    Parameters
    ----------
    model : RobotModel
    dt : float [s]
        Sampling period.
    strategy : str
        One of :data:`redpar_ros.controllers.CONTROLLERS`.
    params : dict, optional
        Gains of ``strategy`` (its ``PARAMS``).
    redundancy : {"min_energy", "anti_backlash"}
    preload : float [N m]
    initial_pose : (3,) array_like, optional
        First guess of the estimator's forward kinematics; by default the
        ``guess`` given to the first :meth:`estimate`.
    feedback_timeout : float [s]
        Feedback older than this is stale (:meth:`feedback_stale`); > 0, inf
        (default) for never. Settable as ``feedback.timeout`` (validated).
    takeover_time : float [s]
        Blend time of a take-over (:class:`Takeover`), in [0, 60]; 0: none, the
        law closes the gap at once. Settable (:attr:`takeover_time`) between
        steps; it applies to the next take-over.
    gap_fallback : bool
        Answer a state after skipped periods by the gap fallback (above).
        Settable (:attr:`gap_fallback`) between steps.
    **common
        Further parameters every strategy shares (``COMMON_PARAMS``).

    Raises
    ------
    ParameterError
        For an unknown strategy or a bad parameter.

    """

    def __init__(self, model, dt, strategy='idc', params=None, redundancy='min_energy',
                 preload=1.0, initial_pose=None, feedback_timeout=math.inf,
                 takeover_time=TAKEOVER_TIME, gap_fallback=True, **common):
        unknown = sorted(set(common) - set(COMMON_PARAMS))
        if unknown:
            raise ParameterError(f'unknown parameter(s) {unknown}; known: '
                                 f"{', '.join(sorted(COMMON_PARAMS))} and the strategy's")
        feedback = Watchdog(feedback_timeout, 'feedback_timeout')  # (ParameterError first)
        self.model = model
        self.dt = float(dt)
        self._torque_bounds = torque_bounds(model.torque_limit)
        self._common = {'redundancy': redundancy, 'preload': preload, **common}
        self._gains = {name: {} for name in CONTROLLERS}
        if strategy in self._gains:
            self._gains[strategy].update(params or {})
        self._ctrls = {}
        self._realtime = False
        self.strategy = strategy
        self.ctrl = self.controller(strategy)
        self.estimator = EncoderStateEstimator(model, initial_pose=initial_pose)
        self._has_guess = initial_pose is not None
        self.feedback = feedback
        self.max_horizon = None
        self.cycles = 0
        self.last_u = None
        self.switches = []
        self.short = 0
        self._pending = {}
        self._started = False
        self._restart = False
        self._steady = 0.0
        self._last_X = None
        self._prepared = None
        self.prepared = 0
        self.takeover_time = takeover_time
        self.takeover = None  # the running Takeover, or None
        self.takeovers = 0    # take-overs started
        self.takeover_holds = 0  # cycles a take-over started again: the drives applied nothing
        self.gap_fallback = gap_fallback
        self.fallbacks = 0       # cycles answered by the gap fallback
        self.late_steps = 0      # steps told ``late`` (the torque a period late)
        self.longest_gap = 0.0   # [s] between two states answered
        self._last_t = None      # time of the last state answered [s]
        self._resume = False     # the active law resumes (bumpless) at the next regular step
        self._fallback_info = None  # last_info of the last step, when the fallback answered it

    @property
    def takeover_time(self):
        """Longest blend time [s] of the next take-over (0: none); see :class:`Takeover`."""
        return self._takeover_time

    @takeover_time.setter
    def takeover_time(self, value):
        self._takeover_time = check_takeover_time(value)

    @property
    def gap_fallback(self):
        """Return True if the gap fallback answers a state after skipped periods (class doc)."""
        return self._gap_fallback

    @gap_fallback.setter
    def gap_fallback(self, value):
        if not isinstance(value, (bool, np.bool_)):
            raise ParameterError(f'gap_fallback must be true or false, got {value!r}')
        self._gap_fallback = bool(value)

    # ------------------------------------------------------------ controllers
    def controller(self, name):
        """Return the controller ``name``, built on first use with the current parameters."""
        if name not in self._ctrls:
            ctrl = make_controller(name, self.model, self.dt,
                                   **self._common, **self._gains.get(name, {}))
            if self._realtime:
                ctrl.realtime = True
            self._ctrls[name] = ctrl
        return self._ctrls[name]

    @property
    def realtime(self):
        """
        Return True in a real-time loop (the controller node, not lockstep).

        Then the controllers may bound a step's time (``Controller.realtime``; GPC's
        ``qp_time_limit``). False (default): exact and deterministic steps.
        """
        return self._realtime

    @realtime.setter
    def realtime(self, on):
        self._realtime = bool(on)
        for ctrl in self._ctrls.values():
            ctrl.realtime = self._realtime

    @property
    def horizon(self):
        """Preview the active law uses (rows of its reference window minus one)."""
        return int(self.ctrl.params.get('horizon', 1))

    @property
    def next_horizon(self):
        """Preview the law will use after the staged changes (>= 1)."""
        name = self._pending.get('strategy', self.strategy)
        default = self.controller(name).params.get('horizon', 1)
        return int(self._pending.get((name, 'horizon'), default))

    @property
    def rows_needed(self):
        """
        Return the reference rows the next step needs.

        Both laws' horizons at a switch, plus one.
        """
        return max(self.horizon, self.next_horizon) + 1

    @property
    def last_info(self):
        """
        Return ``last_info`` of the law that answered the last step.

        That is the active one, or the gap fallback's IDC, with ``"fallback": True``.
        """
        return self.ctrl.last_info if self._fallback_info is None else self._fallback_info

    def params(self, name=None):
        """Return the current (applied) parameters of the controller ``name`` (default: active)."""
        return dict(self.controller(name or self.strategy).params)

    # ------------------------------------------------------------ changes
    def validate(self, changes):
        """
        Check ``changes`` together with those already staged; apply nothing.

        Parameters
        ----------
        changes : dict
            ``"strategy"``, ``"redundancy"``, ``"preload"`` and
            ``(strategy, name)`` -> value for the gains.

        Returns
        -------
        dict
            The converted values, same keys.

        Raises
        ------
        ParameterError
            Naming the parameter, its range and the value; or the key that is
            none of the above (an unknown name, a strategy that does not exist).

        """
        for key in changes:
            self._check_key(key)
        merged = {**self._pending, **changes}
        out = {}
        strategy = merged.get('strategy', self.strategy)
        if 'strategy' in changes:
            if strategy not in CONTROLLERS:
                raise ParameterError(f'unknown strategy {strategy!r}; known: '
                                     f"{', '.join(sorted(CONTROLLERS))}")
            out['strategy'] = strategy
        common = {k: merged[k] for k in COMMON_PARAMS if k in merged}
        for name in CONTROLLERS:
            gains = {k[1]: v for k, v in merged.items() if isinstance(k, tuple) and k[0] == name}
            if not gains and not common:
                continue
            try:
                checked = self.controller(name).validate_params(**common, **gains)
            except ParameterError as exc:  # named by strategy when it is about its gains
                raise ParameterError(f'{name}: {exc}' if gains else str(exc)) from None
            for key in gains:
                if (name, key) in changes:
                    out[(name, key)] = checked[key]
            out.update({k: checked[k] for k in common if k in changes})
        staged = {**self._pending, **out}
        for name in CONTROLLERS:
            if name != strategy and (name, 'horizon') not in changes:
                continue
            horizon = staged.get((name, 'horizon'),
                                 self.controller(name).params.get('horizon', 1))
            if self.max_horizon is not None and horizon > self.max_horizon:
                raise ParameterError(f'{name}: horizon {horizon} needs {horizon + 1} reference '
                                     f'points, the reference carries {self.max_horizon + 1}')
        return out

    @staticmethod
    def _check_key(key):
        """Raise ParameterError unless ``key`` is a key of :meth:`validate`'s ``changes``."""
        if key == 'strategy' or key in COMMON_PARAMS:
            return
        if isinstance(key, tuple) and len(key) == 2 and isinstance(key[1], str):
            if key[0] in CONTROLLERS:
                return                 # (the gain's name: checked by the strategy's own)
            raise ParameterError(f'unknown strategy {key[0]!r} in the change {key!r}; known: '
                                 f"{', '.join(sorted(CONTROLLERS))}")
        raise ParameterError(f'unknown change {key!r}; known: strategy, '
                             f"{', '.join(COMMON_PARAMS)} and (strategy, gain) pairs")

    def request(self, changes):
        """Validate ``changes`` (see :meth:`validate`) and stage them for the next cycle."""
        self._pending.update(self.validate(changes))

    @property
    def pending(self):
        """Staged changes not applied yet."""
        return dict(self._pending)

    def _apply_pending(self, X, u_prev):
        changes, self._pending = self._pending, {}
        common = {k: changes[k] for k in COMMON_PARAMS if k in changes}
        self._common.update(common)
        for name in CONTROLLERS:
            gains = {k[1]: v for k, v in changes.items() if isinstance(k, tuple) and k[0] == name}
            self._gains[name].update(gains)
            if name in self._ctrls and (gains or common):
                self._ctrls[name].set_params(**common, **gains)
                if name == self.strategy and self._started:
                    self._ctrls[name].reset(self._last_X, u_prev)
        target = changes.get('strategy', self.strategy)
        if target != self.strategy:
            self.switches.append(SwitchRecord(self.cycles, self.strategy, target))
            self.strategy = target
            self.ctrl = self.controller(target)
            if self._started:
                self.ctrl.reset(self._last_X, u_prev)

    def request_restart(self):
        """Restart the active law at the next step from its state, e.g. after stale feedback."""
        self._restart = True

    # ------------------------------------------------------------ feedback
    def note_feedback(self, now, restart=True):
        """
        Record that valid feedback arrived at ``now`` [s] (monotonic clock).

        With ``restart``, a gap longer than the timeout since the previous
        feedback (the feedback went stale) restarts the law at the next step,
        cold, from the state it then finds. (Lockstep passes False: simulated
        time stands still while the plant waits.)
        """
        if restart and self._started and self.feedback.expired(now):
            self.request_restart()
        self.feedback.feed(now)

    def feedback_stale(self, now):
        """Return True when the loop has run and its last feedback is older than the timeout."""
        return self._started and self.feedback.expired(now)

    # ------------------------------------------------------------ cycle
    def estimate(self, q, qdot, guess=None):
        """
        State X (6,) from drive angles q (4,) [rad] and velocities qdot (4,) [rad/s].

        ``guess`` (3,) seeds the forward kinematics when no estimate exists yet.
        Raises :class:`redpar_ros.model.ModelError` for readings that fit no pose.
        """
        if not self._has_guess and guess is not None:
            self.estimator.reset(guess)
        X = self.estimator.update(q, qdot)
        self._has_guess = True
        return X

    def prepare(self, window, estimate=True, law=True, t=None):
        """
        Prepare the next step, whose reference window is ``window`` (real time).

        Call after :meth:`step`, before the next state is measured; the next
        :meth:`step` with this same ``window`` object then does only the
        work that needs the state (the law's :meth:`Controller.prepare`; GPC
        prepares, the others do not). Nothing is prepared before the first
        step, after a :meth:`request_restart` or while changes are staged.
        After a step the gap fallback answered, the law resumes here
        (:meth:`Controller.resume` from that cycle's state and torque), so that
        it can prepare; without ``law`` (that torque came late) it resumes at
        the step instead, from the torque the drives report.
        With ``estimate`` the estimator prepares its next :meth:`estimate`
        (``EncoderStateEstimator.prepare``: the same estimate, sooner).
        Without ``law`` only the window is fitted to the horizon ahead, the
        law does not prepare (its preparation assumes the last command is
        applied from the next sample on). ``t`` [s]: the time of ``window``'s
        row 0 on the time axis of :meth:`step` (default: the next step's,
        ``cycles * dt``); a running take-over's blend is added at it.

        Returns
        -------
        bool
            True when the law prepared its step.

        """
        self._prepared = None
        if estimate:
            self.estimator.prepare()
        if not self._started or self._restart or self._pending:
            return False
        if self._resume:  # after the gap fallback's step: the law resumes from it here
            if not law:   # (its torque late: the law resumes at the step, from what the
                return False  # drives report)
            self._resume = False
            self.ctrl.resume(self._last_X, self._applied_or_last(None))
        fitted, short = _fit_window(window, self.horizon + 1)
        fitted = self._blend(fitted, self.cycles * self.dt if t is None else t)
        ready = bool(law) and self.ctrl.prepare(fitted)
        self._prepared = (window, fitted, short, ready)
        return ready

    def prepared_for(self, window):
        """Return True when :meth:`prepare` prepared the law's step for this ``window`` object."""
        return self._prepared is not None and self._prepared[0] is window and self._prepared[3]

    def step(self, X, window, u_applied=None, t=None, late=False):
        """
        Torques u (4,) [N m] for the state X (6,) and the reference window.

        Parameters
        ----------
        X : (6,) ndarray
            The state, e.g. from :meth:`estimate`.
        window : ReferenceWindow
            Row 0 = the sample of X; trimmed to the active law's horizon + 1
            rows (a shorter one is counted in :attr:`short` and passed as it is).
        u_applied : (4,) array_like, optional
            Torque applied over the last period (the plant's report), the
            starting torque of a bumpless switch; by default the last output
            clipped to the torque limits.
        t : float [s], optional
            Time of X on a fixed time axis, for a take-over's blend and the
            gap fallback (the node: its stamp); by default ``cycles * dt``, one
            period per step (the offline loop's ``k dt``).
        late : bool
            The torque cannot be applied over the period it is computed for
            (real time: the period after X's stamp has begun before this step,
            so the drives hold the last torque over it and apply this one a
            period late): with ``gap_fallback`` the gap fallback answers it.

        Raises
        ------
        ValueError
            Before anything changes, for an ``X`` that is not 6 finite numbers,
            a ``u_applied`` that is not 4 finite numbers within the torque limit
            (:func:`~redpar_ros.controllers.base.check_torque`: the drives
            saturate, so a report beyond it is corrupt) and, in a cycle that
            applies staged changes or (re)starts the law, a window with a value
            that is not finite in the rows needed; otherwise the law's step
            refuses a bad X or window (``Controller.step``) before it changes.

        """
        if u_applied is not None:  # (a copy: the controller keeps it)
            u_applied = check_torque(u_applied, 'u_applied', self._torque_bounds)
        if self._pending or not self._started or self._restart:
            # the loop acts on X and the window before the law's step checks them
            check_floats(X, 6, 'X')
            check_reference(window, self.rows_needed)
        if t is None:
            t = self.cycles * self.dt
        gap = None if self._last_t is None else t - self._last_t
        self.late_steps += bool(late)
        skipped = (self._gap_fallback and self._started and gap is not None
                   and (late or gap > GAP_PERIODS * self.dt))
        u_old = None
        if self._pending:
            u_prev = self._applied_or_last(u_applied)  # (used only once started)
            if self._started and self._pending.get('strategy', self.strategy) != self.strategy:
                u_old = self.ctrl.step(X, self._blend(_fit_window(window, self.horizon + 1)[0],
                                                      t))
            self._apply_pending(X, u_prev)
        if not self._started or self._restart:
            takeover = Takeover.needed(X, window, t, self._takeover_time)
            self.ctrl.reset(X)
            self._started = True
            self._restart = self._resume = False
            self._fallback_info = None
            self.takeover = takeover
            self.takeovers += self.takeover is not None
        elif u_applied is not None:
            # The torque the drives really applied (saturated, or recorded in a
            # what-if replay): SMC's Psi (26) and GPC's linearisation use it.
            self.ctrl.take_applied(u_applied)  # (checked above: Controller.applied's checks)
            if self.takeover is not None and self._drives_idle(u_applied):
                # The drives applied no torque while the law commanded some (a plant
                # before its first command, e.g. one restarted whose command reader the
                # controller's writer has not matched yet, or after its timeout): the
                # blend would run away from a robot that does not move. It starts
                # again from the state found, until the drives apply the torques.
                self.takeover = Takeover.needed(X, window, t, self._takeover_time)
                self.takeover_holds += 1
                self._prepared = None  # (prepared with the blend it replaces)
        if self.takeover is not None and self.takeover.over(t):
            self.takeover = None
        prepared, self._prepared = self._prepared, None
        if prepared is not None and prepared[0] is window and u_old is None:
            window, short = prepared[1:3]  # (a running take-over's blend added: prepare)
        else:
            window, short = _fit_window(window, self.horizon + 1)
            window = self._blend(window, t)
        self.short += short
        if gap is not None and gap > self.longest_gap:
            self.longest_gap = gap
        if skipped:
            u = self._fallback(X, window, gap)
        else:
            self._fallback_info = None
            if self._resume:  # bumpless, from the fallback's cycle, as at a switch
                self._resume = False
                self.ctrl.reset(self._last_X, self._applied_or_last(u_applied))
            u = self.ctrl.step(X, window)
            self.prepared += bool(self.ctrl.last_info.get('prepared', False))
        if u_old is not None:
            self.switches[-1].bump = float(np.max(np.abs(u - u_old)))
        self._track_jump(u)
        self.last_u, self._last_X, self._last_t = u, X, t
        self.cycles += 1
        return u

    def _applied_or_last(self, u_applied):
        """
        Return the torque applied over the last period.

        The drives' report, else the last output clipped to the torque limits (zeros
        before the first).
        """
        if u_applied is not None:
            return np.asarray(u_applied, float)
        if self.last_u is None:
            return np.zeros(4)
        lim = self.model.torque_limit
        return np.clip(self.last_u, -lim, lim)

    def _fallback(self, X, window, gap):
        """Return the gap fallback's torques (4,) [N m] for X after ``gap`` [s] (class doc)."""
        idc = self.controller('idc')
        if idc.resolver.signs is None:
            idc.reset(X)  # (anti-backlash: the signs from the null space, as the law's)
        u = idc.held_step(X, window, gap)
        self._fallback_info = {**idc.last_info, 'fallback': True}
        self._resume = True
        self.fallbacks += 1
        return u

    def _drives_idle(self, u_applied):
        """Return True when the drives applied exactly zero torque and the last command was not."""
        return (self.last_u is not None and not np.any(u_applied)
                and bool(np.any(self.last_u)))

    def _blend(self, window, t):
        """``window`` (row 0 at ``t`` [s]) with the running take-over's blend."""
        return window if self.takeover is None else self.takeover.apply(window, t, self.dt)

    def _track_jump(self, u):
        if self.last_u is None or not self.switches:
            return
        rec = self.switches[-1]
        since = self.cycles - rec.cycle
        if since != 0 and not SWITCH_SETTLE <= since < SWITCH_SETTLE + SWITCH_WINDOW:
            return                      # nothing to measure: no array work every cycle
        du = float(np.max(np.abs(u - self.last_u)))
        if since == 0:
            rec.jump = du
            self._steady = 0.0
        else:
            self._steady = max(self._steady, du)
            if since == SWITCH_SETTLE + SWITCH_WINDOW - 1:
                rec.steady = self._steady
