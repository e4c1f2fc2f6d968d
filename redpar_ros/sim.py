"""
The offline closed loop, ``redpar-sim``: trajectory, controller and plant in lockstep.

No ROS: the same objects the nodes use run at the sampling period, one step
after another, faster than real time. The controller sees the state the way
the controller node does: estimated from the four drive encoders by
least-squares forward kinematics, not copied from the plant.

Each period k (time t_k = k dt):

1. the plant's encoders are read (with the seeded noise) and the state X(k) is
   estimated;
2. the controller gets X(k) and the reference window (samples k .. k+N) and
   returns u(k);
3. the plant applies u(k) (saturated) for one period, zero-order hold.

A state the controller misses (``SimConfig.miss_fraction`` and ``stalls``: a
real-time loop that skips periods) is not estimated nor answered: the plant
holds the last torque over it, and the next state answered comes after a gap
(the controller's gap fallback, :class:`redpar_ros.loop.ControlLoop`).

With ``SimConfig.answer_times`` the run emulates the real-time loop's timing
instead of lockstep, event by event: the plant's state k is out at t_k; the
controller, when free, takes the newest state out and answers it after a time
drawn for the law that answers (seeded); the plant's step over [t_m, t_m+1)
applies the newest command that arrived before t_m+1 (held otherwise). An
answer within its period is thus applied as in lockstep, a later one a period
(or more) late, and the states that come while the controller is busy are
skipped. The controller judges ``late`` as the node does
(:class:`redpar_ros.loop.LawTimes`, from the answer times it has seen).

The aberration at t_k compares the true pose at t_k with the desired one.
"""

from __future__ import annotations

import argparse
from collections import deque
from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time

import numpy as np
from redpar_ros.controllers import CONTROLLERS, ParameterError
from redpar_ros.loop import ControlLoop, LawTimes
from redpar_ros.metrics import run_metrics
from redpar_ros.model import ModelError, RobotModel
from redpar_ros.plant import Plant, PlantError
from redpar_ros.trajectory import Trajectory, TrajectoryError

__all__ = ['SimConfig', 'SimResult', 'answer_time_draws', 'answered_steps', 'run', 'main']


@dataclass
class SimConfig:
    """
    What an offline run does (the options of ``redpar-sim``).

    Attributes
    ----------
    strategy : {"gpc", "idc", "smc"}
    redundancy : {"min_energy", "anti_backlash"}
    preload : float [N m]
    noise : float [m]
        Measurement noise at the arm tips (drive angle noise noise / l1 [rad]).
    mismatch : float
        Extra payload as a fraction of the platform's mass and inertia.
    friction : float [N m s/rad]
        Viscous friction at the drive joints of the plant.
    backlash : float [rad]
        Gear backlash of the plant's drives (0: none).
    seed : int
    params : dict
        Extra controller parameters.
    ground_truth : bool
        Give the controller the plant's true state instead of the estimate.
    prepare : bool
        Split each step as the real-time controller node does: after step k,
        :meth:`ControlLoop.prepare` with the window of k+1 (GPC's real-time
        iteration); ``step_time`` is then the step alone, the part that
        needs the state.
    changes : tuple of (int, dict)
        Parameter changes during the run, ``(k, changes)``: staged with
        :meth:`ControlLoop.request` before step k, so step k applies them, as
        the controller node applies a ``ros2 param set`` in its next cycle. Keys
        as :meth:`ControlLoop.request` takes them: ``"strategy"``, the common
        parameters (``"redundancy"``, ``"preload"``, ...) and ``(law, name)``
        for a gain, e.g. ``((600, {"strategy": "smc"}),)``. Steps k in 1..n-1.
        A change at a missed step is staged at the next state answered.
    miss_fraction : float
        Fraction of the states the controller misses, at random (seeded by
        ``seed``, its own stream), in [0, 0.9]: each is answered by no one and
        the plant holds the last torque over it. Step 0 is always answered.
    stalls : tuple of (int, int, int)
        ``(k, n, every)``: from step k for n steps the controller answers only
        every ``every``-th state (k, k + every, ...), as a real-time loop at
        1/every of its rate does; k >= 1, n >= 1, every >= 1.
    gap_fallback : bool
        The controller's gap fallback (:class:`redpar_ros.loop.ControlLoop`).
    answer_times : dict
        ``{strategy: (median, p99)}`` [s]: emulate the real-time loop's timing
        (module docstring) with each law's answer time, from its state's stamp
        to the command at the drives, drawn log-normal with that median and 99th
        percentile (seeded by ``seed``, its own stream; equal: a fixed time). A
        law not given answers at once. Empty (the default): lockstep. Not with
        ``miss_fraction``, ``stalls`` or ``prepare``.

    """

    strategy: str = 'idc'
    redundancy: str = 'min_energy'
    preload: float = 1.0
    noise: float = 0.0
    mismatch: float = 0.0
    friction: float = 0.0
    seed: int = 0
    backlash: float = 0.0
    params: dict = field(default_factory=dict)
    ground_truth: bool = False
    prepare: bool = False
    changes: tuple = ()
    miss_fraction: float = 0.0
    stalls: tuple = ()
    gap_fallback: bool = True
    answer_times: dict = field(default_factory=dict)


@dataclass
class SimResult:
    """
    Arrays of one run, sampled at t_k = k dt (n samples).

    Attributes
    ----------
    t : (n,) [s]
    ref : (n, 3), ref_vel : (n, 3), ref_acc : (n, 3)
        Desired pose, velocity, acceleration.
    pose, velocity : (n, 3)
        True platform state at t_k.
    estimate : (n, 6)
        The state the controller saw.
    q, qdot : (n, 4)
        Encoder readings.
    command, applied : (n, 4) [N m]
        Controller output and the torque the plant applied over [t_k, t_k+1).
    step_time : (n,) [s]
        Controller compute time (0 at a missed step).
    saturated : (n,) bool
    metrics : dict
    answered : (n,) bool
        The states the controller answered (all of them unless states were
        missed); at a missed one ``estimate`` and ``command`` repeat the last
        answered step's.

    """

    config: SimConfig
    dt: float
    t: np.ndarray
    ref: np.ndarray
    ref_vel: np.ndarray
    ref_acc: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    estimate: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    command: np.ndarray
    applied: np.ndarray
    step_time: np.ndarray
    saturated: np.ndarray
    wall_time: float
    metrics: dict
    answered: np.ndarray = None


class _Progress:
    """A plain progress bar on stderr, shown when a run takes more than 2 s."""

    def __init__(self, total, label, stream=sys.stderr, after=2.0):
        self.total, self.label, self.stream = total, label, stream
        self.start = time.perf_counter()
        self.after = after
        self.shown = False
        self.last = 0.0

    def update(self, k):
        now = time.perf_counter()
        if now - self.start < self.after or now - self.last < 0.2:
            return
        self.last = now
        self.shown = True
        frac = (k + 1) / self.total
        bar = '#' * int(30 * frac)
        self.stream.write(f'\r{self.label} [{bar:<30}] {100 * frac:5.1f} %')
        self.stream.flush()

    def close(self):
        if self.shown:
            self.stream.write(f"\r{self.label} [{'#' * 30}] 100.0 %\n")
            self.stream.flush()


def answered_steps(config: SimConfig, n):
    """
    Return the steps (n,) bool whose state the controller answers.

    From ``miss_fraction`` and ``stalls``; ParameterError for a bad value.
    """
    frac = config.miss_fraction
    if isinstance(frac, bool) or not isinstance(frac, (int, float)) or not 0 <= frac <= 0.9:
        raise ParameterError(f'miss_fraction must be a number in [0, 0.9], got {frac!r}')
    out = np.ones(n, bool)
    if frac:
        out &= np.random.default_rng([int(config.seed), 1]).random(n) >= frac
    for stall in config.stalls:
        try:
            k0, length, every = (int(v) for v in stall)
            valid = (all(float(v) == int(v) for v in stall)  # (3 of them: the unpacking)
                     and k0 >= 1 and length >= 1 and every >= 1)
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ParameterError(f'a stall is (k >= 1, n >= 1, every >= 1), got {stall!r}')
        ks = np.arange(k0, min(n, k0 + length))
        out[ks] = (ks - k0) % every == 0
    out[0] = True
    return out


#: The standard normal's 99th percentile: a log-normal's p99 is median exp(2.3263 sigma).
_Z99 = 2.3263478740408408


def answer_time_draws(config: SimConfig):
    """
    Return ``draw(strategy) -> seconds`` for :attr:`SimConfig.answer_times`.

    None when it is empty; ParameterError for a bad value (an unknown law, a time
    that is not finite, negative or 1 s or more, a p99 below its median) or a
    combination not emulated.
    """
    times = config.answer_times
    if not times:
        return None
    if not isinstance(times, dict):
        raise ParameterError(f'answer_times is {{law: (median, p99)}}, got {times!r}')
    if config.miss_fraction or config.stalls or config.prepare:
        raise ParameterError("answer times emulate the loop's timing: not with missed "
                             'states, stalls or prepare')
    params = {}
    for law, value in times.items():
        if law not in CONTROLLERS:
            raise ParameterError(f'answer time of an unknown law {law!r} '
                                 f"(laws: {', '.join(sorted(CONTROLLERS))})")
        try:
            median, p99 = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ParameterError(f'answer time of {law}: (median, p99) [s], '
                                 f'got {value!r}') from None
        if not (math.isfinite(median) and math.isfinite(p99) and 0.0 <= median <= p99 < 1.0):
            raise ParameterError(f'answer time of {law}: 0 <= median <= p99 < 1 s, '
                                 f'got {value!r}')
        sigma = math.log(p99 / median) / _Z99 if median > 0.0 else 0.0
        params[law] = (median, sigma)
    rng = np.random.default_rng([int(config.seed), 2])

    def draw(law):
        median, sigma = params.get(law, (0.0, 0.0))
        return median * math.exp(sigma * rng.standard_normal()) if sigma else median
    return draw


class _Timing:
    """
    The emulated real-time loop's clock (:attr:`SimConfig.answer_times`).

    :meth:`cycles` yields the controller's cycles that start before the plant's
    tick k + 1: each takes the newest state out when the controller is free;
    :meth:`answered` queues its command at the time it reaches the drives;
    :meth:`applied` is the torque of the plant's step over [t_k, t_k+1), the
    newest command that arrived before t_k+1.
    """

    _EPS = 1e-9  # [periods] (a time on a tick is on it, not before it)

    def __init__(self, draw, dt, fallback):
        self.draw, self.dt, self.fallback = draw, dt, fallback
        self.times = LawTimes()
        self.free = 0.0       # [s] when the controller is free again
        self.next = 0         # the first state it may take
        self.queue = deque()  # (the step it is applied from, the state it answers, u)
        self.u = np.zeros(4)
        self.answering = None  # (state, start) of the cycle in progress
        self.late_commands = self.superseded = 0

    def cycles(self, k):
        """
        Yield (j, start [s]) of each cycle that starts before t_k+1.

        Each is on the newest state j out at its start: j = k (a cycle that started
        before t_k was yielded at an earlier tick).
        """
        dt = self.dt
        while True:
            start = max(self.free, self.next * dt)
            if start >= (k + 1 - self._EPS) * dt:
                return
            j = min(math.floor(start / dt + self._EPS), k)
            self.answering = (j, start)
            yield j, start

    def late(self, law, start, j):
        """Return the node's judgement: the law would answer state j after its period began."""
        return self.fallback and self.times.late(start, j * self.dt, self.dt, law)

    def answered(self, u, law, fallback):
        """
        Queue the answer ``u`` (4,) of the cycle in progress.

        The cycle in progress answered ``u`` by ``law`` (the fallback's: IDC).
        """
        j, start = self.answering
        cycle = self.draw('idc' if fallback else law)
        self.times.learn(law, cycle, fallback)
        arrival = start + cycle
        m = max(math.floor(arrival / self.dt + self._EPS), j)
        self.queue.append((m, j, np.array(u, float)))
        self.free, self.next = arrival, j + 1

    def applied(self, k):
        """
        Return the torque (4,) [N m] the drives hold over [t_k, t_k+1).

        It is the newest command arrived before t_k+1 (one that a newer one overtook
        before a tick is never applied: :attr:`superseded`; one applied from a later
        period than its state's counts in :attr:`late_commands`).
        """
        newest = None
        while self.queue and self.queue[0][0] <= k:
            self.superseded += newest is not None
            newest = self.queue.popleft()
        if newest is not None:
            m, j, self.u = newest
            self.late_commands += m > j
        return self.u


def run(config: SimConfig, model: RobotModel | None = None,
        trajectory: Trajectory | None = None, progress=False, recorder=None):
    """
    Run the offline closed loop and return a :class:`SimResult`.

    Parameters
    ----------
    config : SimConfig
        What the run does (the options of ``redpar-sim``).
    model : RobotModel, optional
        The controller's model (and the plant's, plus the mismatch); the
        reference robot by default.
    trajectory : Trajectory, optional
        The default trajectory by default.
    progress : bool
        Show a progress bar on runs longer than a few seconds.
    recorder : callable, optional
        Called as ``recorder(k, t, fields)`` each period with the data the ROS
        nodes would publish (used to write the run to MCAP).

    """
    model = model or RobotModel.default()
    dt = model.dt_default
    traj = trajectory or Trajectory.default(dt=dt)
    dt = traj.dt
    loop = ControlLoop(model, dt, config.strategy, config.params, redundancy=config.redundancy,
                       preload=config.preload, initial_pose=traj.initial_pose,
                       gap_fallback=config.gap_fallback)
    plant = Plant(model, dt=dt, noise_std_m=config.noise, seed=config.seed,
                  payload_fraction=config.mismatch, joint_friction=config.friction,
                  backlash=config.backlash)
    y0 = traj.initial_pose
    plant.reset(y0)
    n = traj.n_samples
    draw = answer_time_draws(config)
    answered = answered_steps(config, n) if draw is None else np.zeros(n, bool)
    answered_at = np.flatnonzero(answered)  # (the steps answered, for the next one after k)
    schedule = {}
    for k, changes in config.changes:
        if not (isinstance(k, (int, np.integer)) and 1 <= k < n):
            raise ParameterError(f'a parameter change at step {k!r}: steps are 1..{n - 1}')
        loop.validate(dict(changes))  # (a bad change fails before the run, naming it)
        schedule.setdefault(int(k), {}).update(changes)
    t = np.arange(n) * dt
    pose = np.empty((n, 3))
    vel = np.empty((n, 3))
    estimate = np.empty((n, 6))
    qs = np.empty((n, 4))
    qds = np.empty((n, 4))
    cmd = np.empty((n, 4))
    applied = np.empty((n, 4))
    step_time = np.empty(n)
    sat = np.zeros(n, bool)
    bar = _Progress(n, f'{config.strategy}/{config.redundancy}') if progress else None
    wall0 = time.perf_counter()
    prepared = None
    prepare_time = []
    staged = {}
    ref = None
    if draw is not None:  # the real-time loop's timing, emulated (module docstring)
        timing = _Timing(draw, dt, config.gap_fallback)
    for k in range(n):
        q, qd = plant.encoders()
        qs[k], qds[k], pose[k], vel[k] = q, qd, plant.pose, plant.velocity
        if k in schedule:
            staged.update(schedule[k])
        if draw is not None:
            step_time[k] = 0.0
            for j, start in timing.cycles(k):  # the cycles before tick k + 1 (on state k)
                X = plant.state if config.ground_truth else loop.estimate(q, qd)
                if staged:
                    loop.request(staged)
                    staged = {}
                ref = traj.window(j, loop.next_horizon)
                t0 = time.perf_counter()
                u = loop.step(X, ref, u_applied=applied[j - 1] if j else None, t=j * dt,
                              late=timing.late(loop.strategy, start, j))
                step_time[j] = time.perf_counter() - t0
                timing.answered(u, loop.strategy, bool(loop.last_info.get('fallback')))
                answered[j] = True
            torque = timing.applied(k)  # the newest command that arrived before tick k + 1
        else:
            if answered[k]:
                X = plant.state if config.ground_truth else loop.estimate(q, qd)
                if staged:  # staged between two steps, like a request to the node
                    loop.request(staged)
                    staged = {}
                    prepared = None  # (the window's length may change with the law)
                ref = traj.window(k, loop.next_horizon) if prepared is None else prepared
                t0 = time.perf_counter()
                # The first step resets the law with X; later ones learn the torque the
                # plant applied over the last period (as the node does from its feedback).
                u = loop.step(X, ref, u_applied=applied[k - 1] if k else None, t=k * dt)
                step_time[k] = time.perf_counter() - t0
            else:  # missed: the plant holds the last torque over this period
                step_time[k] = 0.0
            torque = u
        # (a missed state: the last answered step's; state 0 is always answered)
        estimate[k], cmd[k] = X, u
        res = plant.step(torque)
        applied[k] = res.applied
        if config.prepare and answered[k]:  # (lockstep only)
            i = int(np.searchsorted(answered_at, k, side='right'))
            if i < len(answered_at):
                j = int(answered_at[i])  # the next state answered (k + 1 unless missed)
                prepared = traj.window(j, loop.horizon)
                t0 = time.perf_counter()
                loop.prepare(prepared, estimate=not config.ground_truth, t=j * dt)
                prepare_time.append(time.perf_counter() - t0)
        # the law's saturation counts at its own steps, and in lockstep over a missed one
        law_saturated = (draw is None or answered[k]) and loop.last_info.get('saturated', False)
        sat[k] = bool(res.saturated.any() or law_saturated)
        if recorder is not None:
            recorder(k, t[k], {'ref': ref if answered[k] else None, 'pose': pose[k],
                               'velocity': vel[k], 'q': q, 'qdot': qd,
                               'command': u if answered[k] else None, 'applied': res.applied})
        if bar is not None:
            bar.update(k)
    wall = time.perf_counter() - wall0
    if bar is not None:
        bar.close()
    ref_y = traj.positions[:n]
    metrics = run_metrics(pose, ref_y, applied, dt, config.strategy, config.redundancy,
                          step_time[answered])
    metrics['saturated_steps'] = int(sat.sum())
    metrics['missed_steps'] = int(n - answered.sum())
    metrics['fallback_steps'] = int(loop.fallbacks)
    if draw is not None:  # answers applied a period or more after their own
        metrics['late_commands'] = int(timing.late_commands)
        metrics['superseded_commands'] = int(timing.superseded)
        metrics['late_steps'] = int(loop.late_steps)
    metrics['prepared_steps'] = int(loop.prepared)
    if prepare_time:  # [us] of ControlLoop.prepare, off the path from state to torque
        metrics['prepare_time_us'] = {'median': float(np.median(prepare_time) * 1e6),
                                      'p99': float(np.percentile(prepare_time, 99) * 1e6)}
    metrics['realtime_factor'] = float(n * dt / wall)
    metrics.update(noise_m=config.noise, mismatch=config.mismatch, preload_nm=config.preload,
                   backlash_rad=config.backlash, friction=config.friction)
    return SimResult(config, dt, t, ref_y, traj.velocities[:n], traj.accelerations[:n],
                     pose, vel, estimate, qs, qds, cmd, applied, step_time, sat, wall, metrics,
                     answered)


def build_parser():
    """Build the parser of the command-line options of ``redpar-sim``."""
    p = argparse.ArgumentParser(
        prog='redpar-sim',
        description='Offline closed loop (no ROS): trajectory, controller and plant in '
                    'lockstep at the sampling period. Writes DIR/metrics.json and '
                    'DIR/run.mcap.')
    p.add_argument('--strategy', choices=sorted(CONTROLLERS), default='idc')
    p.add_argument('--redundancy', choices=('min_energy', 'anti_backlash'),
                   default='min_energy')
    p.add_argument('--preload', type=float, default=1.0, metavar='NM',
                   help='anti-backlash preload [N m] (default 1.0)')
    p.add_argument('--noise', type=float, default=0.0, metavar='STD',
                   help='measurement noise std at the arm tips [m] (default 0)')
    p.add_argument('--mismatch', type=float, default=0.0, metavar='FRACTION',
                   help="extra payload as a fraction of the platform's mass and inertia")
    p.add_argument('--friction', type=float, default=0.0, metavar='B',
                   help='viscous drive friction of the plant [N m s/rad] (default 0)')
    p.add_argument('--backlash', type=float, default=0.0, metavar='RAD',
                   help="gear backlash of the plant's drives [rad] (default 0)")
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--trajectory', type=Path, default=None, metavar='FILE',
                   help='path YAML (default: config/trajectory.yaml)')
    p.add_argument('--robot', type=Path, default=None, metavar='FILE',
                   help='robot YAML (default: config/robot.yaml)')
    p.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                   help='controller parameter, e.g. kp=18000 or horizon=20 (repeatable)')
    p.add_argument('--change', action='append', default=[], metavar='K:NAME=VALUE',
                   help='a parameter change staged before step K, as a `ros2 param set` '
                        'of the controller node: strategy=smc, preload=2.0, idc.kp=18000 '
                        '(repeatable)')
    p.add_argument('--miss-fraction', type=float, default=0.0, metavar='F',
                   help='fraction of the states the controller misses at random (seeded; '
                        'the plant holds the last torque over each), in [0, 0.9]')
    p.add_argument('--stall', action='append', default=[], metavar='K:N:EVERY',
                   help='from step K for N steps the controller answers only every EVERY-th '
                        'state, as a real-time loop at 1/EVERY of its rate (repeatable)')
    p.add_argument('--answer-time', action='append', default=[], metavar='LAW=MS[:P99_MS]',
                   help="emulate the real-time loop's timing: LAW answers each state this "
                        'long after its stamp (median [ms], and its 99th percentile: '
                        'log-normal, seeded), the plant applies the newest command that '
                        'arrived before each tick, states that come while the controller '
                        'is busy are skipped; a law not given answers at once (repeatable, '
                        'once per law: --answer-time gpc=0.9:2 --answer-time idc=0.3:0.6)')
    p.add_argument('--no-gap-fallback', action='store_true',
                   help='the active law answers every state, also after missed ones (by '
                        'default IDC with its gains scaled to the gap does)')
    p.add_argument('--ground-truth', action='store_true',
                   help='feed the controller the true state instead of the encoder estimate')
    p.add_argument('--no-record', action='store_true', help='do not write run.mcap')
    p.add_argument('--out', type=Path, default=Path('out/sim'), metavar='DIR')
    return p


def _parse_params(items):
    out = {}
    for item in items:
        if '=' not in item:
            raise ParameterError(f'--param takes NAME=VALUE, got {item!r}')
        key, val = item.split('=', 1)
        try:
            import yaml
            out[key.strip()] = yaml.safe_load(val)
        except Exception as exc:  # noqa: BLE001 - reported as a parameter error
            raise ParameterError(f'--param {key}: cannot parse {val!r}: {exc}') from exc
    return out


def _parse_changes(items):
    """
    Parse ``--change K:NAME=VALUE`` items into :attr:`SimConfig.changes`.

    Node names: a gain ``law.name`` becomes the key ``(law, name)``.
    """
    out = []
    for item in items:
        step, sep, assignment = item.partition(':')
        try:
            k = int(step)
        except ValueError:
            raise ParameterError(f'--change takes K:NAME=VALUE, got {item!r}') from None
        if not sep or '=' not in assignment:
            raise ParameterError(f'--change takes K:NAME=VALUE, got {item!r}')
        (name, value), = _parse_params([assignment]).items()
        law, dot, gain = name.partition('.')
        out.append((k, {(law, gain) if dot else name: value}))
    return tuple(out)


def _parse_stalls(items):
    """``--stall K:N:EVERY`` items -> :attr:`SimConfig.stalls`."""
    out = []
    for item in items:
        parts = item.split(':')
        try:
            out.append(tuple(int(v) for v in parts))
        except ValueError:
            raise ParameterError(f'--stall takes K:N:EVERY (integers), got {item!r}') from None
        if len(parts) != 3:
            raise ParameterError(f'--stall takes K:N:EVERY (integers), got {item!r}')
    return tuple(out)


def _parse_answer_times(items):
    """``--answer-time LAW=MS[:P99_MS]`` items -> :attr:`SimConfig.answer_times` [s]."""
    out = {}
    for item in items:
        law, sep, value = item.partition('=')
        try:
            times = [float(v) * 1e-3 for v in value.split(':')]
        except ValueError:
            times = []
        if not sep or len(times) not in (1, 2):
            raise ParameterError(f'--answer-time takes LAW=MS[:P99_MS], got {item!r}')
        out[law.strip()] = (times[0], times[-1])
    return out


def main(argv=None):
    """Entry point of ``redpar-sim``."""
    args = build_parser().parse_args(argv)
    try:
        model = RobotModel.from_yaml(args.robot) if args.robot else RobotModel.default()
        traj = (Trajectory.from_yaml(args.trajectory, dt=model.dt_default) if args.trajectory
                else Trajectory.default(dt=model.dt_default))
        traj.validate(model)
        config = SimConfig(strategy=args.strategy, redundancy=args.redundancy,
                           preload=args.preload, noise=args.noise, mismatch=args.mismatch,
                           friction=args.friction, seed=args.seed, backlash=args.backlash,
                           params=_parse_params(args.param), ground_truth=args.ground_truth,
                           changes=_parse_changes(args.change),
                           miss_fraction=args.miss_fraction, stalls=_parse_stalls(args.stall),
                           gap_fallback=not args.no_gap_fallback,
                           answer_times=_parse_answer_times(args.answer_time))
        answered_steps(config, 1)  # (a bad --miss-fraction or --stall fails before the run)
        answer_time_draws(config)  # (and a bad --answer-time)
        args.out.mkdir(parents=True, exist_ok=True)
        recorder = None
        writer = None
        if not args.no_record:
            try:
                from redpar_ros.simrecord import SimRecorder
            except ImportError:
                SimRecorder = None
            if SimRecorder is not None:
                writer = SimRecorder(args.out / 'run.mcap', config, traj,
                                     robot_file=args.robot, trajectory_file=args.trajectory,
                                     robot_name=model.name)
                recorder = writer.record
        try:
            result = run(config, model, traj, progress=True, recorder=recorder)
        finally:
            if writer is not None:
                writer.close()
    except (ModelError, TrajectoryError, ParameterError, PlantError, OSError,
            ValueError) as exc:  # ValueError covers RecordingError
        print(f'redpar-sim: error: {exc}', file=sys.stderr)
        return 2
    with open(args.out / 'metrics.json', 'w') as fh:
        json.dump(result.metrics, fh, indent=2)
    m = result.metrics
    changed = f' ({len(config.changes)} parameter change(s))' if config.changes else ''
    if m['missed_steps'] or m['fallback_steps']:
        changed += (f" ({m['missed_steps']} states missed, {m['fallback_steps']} answered by "
                    f'the gap fallback)')
    if 'late_commands' in m:
        changed += (f" ({m['late_commands']} commands applied a period or more late, "
                    f"{m['superseded_commands']} overtaken by a newer one)")
    print(f"{m['strategy']}/{m['redundancy']}{changed}: {m['steps']} steps, "
          f"RMS {m['rms_position_error_m'] * 1e6:.4f} um, "
          f"max {m['max_position_error_m'] * 1e6:.4f} um, "
          f"effort {m['torque_effort']:.4f} N^2 m^2 s, "
          f"{m['realtime_factor']:.1f}x real time -> {args.out}/metrics.json")
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
