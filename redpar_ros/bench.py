"""
``redpar-bench``: timing of the model, the plant and the controllers.

A separate command, not a test (``make bench``). It prints microseconds per
call (median and 99th percentile, every call timed on its own with
``time.perf_counter_ns``) over a fixed, seeded set of states in the working
region, next to the 1 ms sampling period and the targets:

* model: ``forward_dynamics`` (target <= 30 us), ``inverse_dynamics`` and the
  linearisation ``linearize``;
* one plant step at a 1 ms period (target <= 100 us; the plant is reset to a
  new state every 100 steps so that it stays in the workspace, the resets are
  not timed);
* the controller step of every registered strategy (idc, smc, gpc) and
  redundancy mode (min_energy, anti_backlash), from the offline closed loop
  (:func:`redpar_ros.sim.run`: ``metrics["step_time_us"]``), and the offline
  real-time factor of each strategy (its min_energy run); GPC once more split
  as the real-time controller node splits it (``SimConfig(prepare=True)``):
  ``controller_step_us.gpc_prepared.<redundancy>``, the step after
  ``GPC.prepare`` (the part on the path from the state to the torque) with
  ``prepare_median``/``prepare_p99`` [us] and ``prepared_steps``;
* GPC's step time against its horizon N = 5, 10, 20, 40 (anti_backlash, so
  that the QP is solved), over the first 1 s of the trajectory by default;
  skipped when GPC is not registered.

* the ROS loop at 1 kHz in real time (``ros``, :mod:`redpar_ros.nodes.bench_loop`):
  ``redpar-bringup --mode realtime --record`` as separate processes and
  ``--composed``, for each strategy, ``--ros-duration`` (20) s each: the
  achieved period, the late cycles, the feedback-to-command latency and the
  CPU of each node (``ros_loop.<separate|composed>.<strategy>``), and the
  costs of one cycle's pieces (``ros_costs``). Needs rclpy; skipped without.

The results are merged into ``bench-results.json`` (``--out``): keys of an
existing file that this run does not produce are kept. An ``--out`` that is not
a JSON object (corrupt, a list, a folder) is refused before anything runs
(one line, exit 2): the file is never replaced by a merge that lost its keys.

Options: ``--quick`` (fewer calls, model and plant only), ``--only
model|controllers|horizon|ros``, ``--calls N``, ``--horizon-steps K`` (periods
of each horizon run, 1000 by default: a long horizon is slow),
``--ros-duration S``, ``--rt-priority N`` (the ROS loop and the soak as
``redpar-bringup --rt-priority N``), ``--soak S`` (instead of the rest: the loop for S
seconds, >= 600 for the soak, memory and rate sampled; ``ros_soak``),
``--out FILE``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import platform
import sys
import time

import numpy as np

__all__ = ['main', 'time_calls', 'bench_model', 'bench_controllers', 'bench_horizon',
           'ResultsError', 'read_results', 'write_results', 'check_options']
# ``ros`` (the real-time ROS loop) is in redpar_ros.nodes.bench_loop: rclpy only there.

PERIOD_US = 1000.0
TARGETS_US = {'forward_dynamics': 30.0, 'plant_step': 100.0}
#: Issue 3 section 6: controller step targets [us], (median, p99 or None).
STEP_TARGETS_US = {'idc': (50.0, None), 'smc': (50.0, None), 'gpc': (300.0, 600.0)}
HORIZONS = (5, 10, 20, 40)
REDUNDANCY = ('min_energy', 'anti_backlash')
SEED = 12345
N_STATES = 256
RESET_EVERY = 100
HORIZON_STEPS = 1000    # 1 s of motion: start ramp, first line, line-arc junction

# The working region of the benchmark states (inside the robot's |E| <= 0.10, |psi| <= 0.20).
MAX_RADIUS = 0.08
MAX_PSI = 0.15


def _stats(ns):
    """Median and 99th percentile [us] of per-call times [ns]."""
    us = np.asarray(ns, float) * 1e-3
    return {'median': float(np.median(us)), 'p99': float(np.percentile(us, 99))}


def time_calls(fn, args_list, n_calls, warmup=200):
    """
    Time ``fn(*args)`` call by call, cycling through ``args_list``.

    Returns the per-call times [ns] (n_calls,).
    """
    clock = time.perf_counter_ns
    m = len(args_list)
    for i in range(min(warmup, n_calls)):
        fn(*args_list[i % m])
    out = np.empty(n_calls, dtype=np.int64)
    for i in range(n_calls):
        args = args_list[i % m]
        t0 = clock()
        fn(*args)
        out[i] = clock() - t0
    return out


def bench_states(model, n=N_STATES, seed=SEED):
    """
    Return fixed seeded states: poses, velocities, torques, accelerations.

    Poses with |E| <= 0.08, |psi| <= 0.15; every pose checked reachable by the model.
    """
    rng = np.random.default_rng(seed)
    r = MAX_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(-np.pi, np.pi, n)
    poses = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-MAX_PSI, MAX_PSI, n)], 1)
    vel = np.concatenate([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(-0.5, 0.5, (n, 1))], 1)
    torque = rng.uniform(-5.0, 5.0, (n, 4))
    acc = np.concatenate([rng.uniform(-2.0, 2.0, (n, 2)), rng.uniform(-10.0, 10.0, (n, 1))], 1)
    for p in poses:
        model.drive_angles(p)
    return poses, vel, torque, acc


def bench_model(model, n_calls):
    """
    Per-call times of the model's dynamics and of one plant step.

    Returns (model_us, plant_step_us).
    """
    from redpar_ros.plant import Plant

    poses, vel, torque, acc = bench_states(model)
    states = list(zip(poses, vel, torque, acc))
    model_us = {
        'forward_dynamics': _stats(time_calls(
            model.forward_dynamics, [(p, v, u) for p, v, u, _ in states], n_calls)),
        'inverse_dynamics': _stats(time_calls(
            model.inverse_dynamics, [(p, v, a) for p, v, _, a in states], n_calls)),
        'linearisation': _stats(time_calls(
            model.linearize, [(np.concatenate([p, v]), u) for p, v, u, _ in states], n_calls)),
    }
    # Plant: hold the torque that keeps the reset state's velocity (no acceleration),
    # reset to the next state every RESET_EVERY steps; resets are not timed.
    plant = Plant(model, dt=PERIOD_US * 1e-6)
    hold = [model.inverse_dynamics(p, v, np.zeros(3)) for p, v, _, _ in states]
    clock = time.perf_counter_ns
    times = np.empty(n_calls, dtype=np.int64)
    warm = min(200, n_calls)
    i = k = 0
    while i < n_calls + warm:
        s = k % len(states)
        plant.reset(states[s][0], states[s][1])
        u = hold[s]
        for _ in range(RESET_EVERY):
            if i >= n_calls + warm:
                break
            t0 = clock()
            plant.step(u)
            dt_ns = clock() - t0
            if i >= warm:
                times[i - warm] = dt_ns
            i += 1
        k += 1
    return model_us, _stats(times)


class _FirstSamples:
    """
    The first ``n`` samples of a trajectory, for a shorter offline run.

    Everything but ``n_samples`` is the trajectory's own (the reference windows
    look ahead into the rest of it, as in the full run).
    """

    def __init__(self, traj, n):
        self._traj = traj
        self.n_samples = min(int(n), traj.n_samples)

    def __getattr__(self, name):
        return getattr(self._traj, name)


def _run_sim(strategy, redundancy, params=None, max_steps=None, prepare=False):
    from redpar_ros.sim import run, SimConfig
    from redpar_ros.trajectory import Trajectory
    traj = None
    if max_steps:
        traj = _FirstSamples(Trajectory.default(), max_steps)
    res = run(SimConfig(strategy=strategy, redundancy=redundancy, params=dict(params or {}),
                        prepare=prepare), trajectory=traj)
    st = res.metrics['step_time_us']
    out = {'median': float(st['median']), 'p99': float(st['p99'])}
    if prepare:
        out['prepare_median'] = round(res.metrics['prepare_time_us']['median'], 3)
        out['prepare_p99'] = round(res.metrics['prepare_time_us']['p99'], 3)
        out['prepared_steps'] = res.metrics['prepared_steps']
    return out, float(res.metrics['realtime_factor'])


def bench_controllers(strategies, log=print):
    """
    Measure controller step times and real-time factors from offline closed-loop runs.

    Returns (controller_step_us, offline_realtime_factor, skipped) where skipped
    maps a strategy/redundancy to the error that stopped its run.
    """
    steps, rtf, skipped = {}, {}, {}
    for strategy in strategies:
        for redundancy in REDUNDANCY:
            log(f'  running {strategy}/{redundancy} ...')
            try:
                st, factor = _run_sim(strategy, redundancy)
            except Exception as exc:  # noqa: BLE001 - reported, the bench goes on
                skipped[f'{strategy}/{redundancy}'] = f'{type(exc).__name__}: {exc}'
                continue
            steps.setdefault(strategy, {})[redundancy] = st
            if redundancy == 'min_energy':
                rtf[strategy] = factor
    if 'gpc' in strategies:  # the real-time node's split: the step after GPC.prepare
        for redundancy in REDUNDANCY:
            log(f'  running gpc/{redundancy}, prepared ...')
            try:
                st, _ = _run_sim('gpc', redundancy, prepare=True)
            except Exception as exc:  # noqa: BLE001 - reported, the bench goes on
                skipped[f'gpc_prepared/{redundancy}'] = f'{type(exc).__name__}: {exc}'
                continue
            steps.setdefault('gpc_prepared', {})[redundancy] = st
    return steps, rtf, skipped


def bench_horizon(horizons=HORIZONS, max_steps=None, log=print):
    """
    Measure the GPC step time against the horizon N (anti_backlash).

    Each run covers the first ``max_steps`` periods of the default trajectory (all
    when None or 0).

    Returns (results, skipped).
    """
    out, skipped = {}, {}
    for n in horizons:
        log(f'  running gpc/anti_backlash, horizon {n} ...')
        try:
            st, _ = _run_sim('gpc', 'anti_backlash', {'horizon': int(n)}, max_steps)
        except Exception as exc:  # noqa: BLE001
            skipped[f'gpc horizon {n}'] = f'{type(exc).__name__}: {exc}'
            continue
        out[str(n)] = st
    return out, skipped


def machine_info():
    import numpy
    return {
        'processor': platform.processor(),
        'machine': platform.machine(),
        'cpu_count': os.cpu_count(),
        'python': platform.python_version(),
        'numpy': numpy.__version__,
        'openblas_coretype': os.environ.get('OPENBLAS_CORETYPE'),
        # Other processes compete for the CPUs: the p99 figures depend on it.
        'load_average_1min': (os.getloadavg()[0] if hasattr(os, 'getloadavg') else None),
    }


def merge(old, new):
    """Recursive merge of ``new`` into a copy of ``old`` (new values win)."""
    out = dict(old)
    for key, val in new.items():
        if isinstance(val, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], val)
        else:
            out[key] = val
    return out


class ResultsError(ValueError):
    """A results file that cannot be merged into (the text says why; nothing was written)."""


def read_results(path):
    """
    Return the results already in ``path`` (``{}`` when it does not exist).

    Raises
    ------
    ResultsError
        ``path`` is a folder, its folder does not exist, or it is not a readable
        JSON object (corrupt, truncated, a list): merging would lose its keys.

    """
    path = Path(path)
    if path.is_dir():
        raise ResultsError(f'{path}: is a directory, not a results file')
    if not path.parent.is_dir():
        raise ResultsError(f'{path}: cannot write the results: {path.parent} is not a '
                           'directory')
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text(encoding='utf-8'))
    except OSError as exc:
        raise ResultsError(f'{path}: cannot read the results file ({exc.strerror})') from exc
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ResultsError(f'{path}: not a JSON results file ({exc}); give another --out or '
                           'move it away') from exc
    if not isinstance(old, dict):
        raise ResultsError(f'{path}: holds a JSON {type(old).__name__}, not an object of '
                           'results; give another --out or move it away')
    return old


def write_results(path, results):
    """
    Merge ``results`` into the JSON file ``path`` (created when missing).

    Written to ``path.tmp`` and renamed: ``path`` is whole, the old or the new one.

    Raises
    ------
    ResultsError
        See :func:`read_results`, or the file cannot be written; ``path`` is left
        as it was, no ``.tmp`` file stays.

    """
    path = Path(path)
    merged = merge(read_results(path), results)
    tmp = path.with_name(path.name + '.tmp')
    try:
        tmp.write_text(json.dumps(merged, indent=2, sort_keys=True) + '\n', encoding='utf-8')
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ResultsError(f'{path}: cannot write the results ({exc.strerror or exc})') from exc
    return merged


def check_options(args):
    """Return the error text of the first invalid option of ``args`` (None if all are valid)."""
    if args.calls is not None and args.calls < 1:
        return '--calls must be >= 1'
    if args.horizon_steps < 0:
        return (f'--horizon-steps must be >= 0 (0: the whole trajectory), '
                f'got {args.horizon_steps}')
    if not (math.isfinite(args.ros_duration) and args.ros_duration > 0):
        return f'--ros-duration must be a number of seconds > 0, got {args.ros_duration}'
    if args.ros_quiet is not None and not (math.isfinite(args.ros_quiet)
                                           and 0 < args.ros_quiet <= 100):
        return f'--ros-quiet must be a percentage in (0, 100], got {args.ros_quiet}'
    if args.rt_priority != 0 and not 2 <= args.rt_priority <= 99:
        return ('--rt-priority must be 0 (normal scheduling) or a SCHED_FIFO priority '
                f'2-99, got {args.rt_priority}')
    if args.soak is not None and not (math.isfinite(args.soak) and args.soak > 0):
        return f'--soak must be a number of seconds > 0, got {args.soak}'
    return None


def _row(name, st, target=None, target_p99=None):
    if target is None:
        tgt = ' ' * 11
    elif target_p99 is None:
        tgt = f'<= {target:8.0f}'
    else:
        tgt = f'<= {target:3.0f} / {target_p99:3.0f}'
    ok = ''
    if target is not None:
        met = st['median'] <= target and (target_p99 is None or st['p99'] <= target_p99)
        ok = 'ok' if met else 'MISSED'
    return (f"  {name:<36} {st['median']:10.1f} {st['p99']:10.1f}   {tgt}  "
            f"{100.0 * st['median'] / PERIOD_US:6.1f} %  {ok}")


def _header(title):
    return (f"\n{title}\n  {'':<36} {'median us':>10} {'p99 us':>10}   {'target':>11}  "
            f"{'of 1 ms':>8}")


def build_parser():
    p = argparse.ArgumentParser(
        prog='redpar-bench',
        description='Time the model, the plant and the controllers (us per call, median '
                    'and p99) and merge the results into bench-results.json.')
    p.add_argument('--quick', action='store_true',
                   help='fewer calls, model and plant only')
    p.add_argument('--only', choices=('model', 'controllers', 'horizon', 'ros'), default=None,
                   help='run one part only')
    p.add_argument('--calls', type=int, default=None, metavar='N',
                   help='timed calls per model function and plant (default 10000; '
                        '2000 with --quick)')
    p.add_argument('--horizon-steps', type=int, default=HORIZON_STEPS, metavar='K',
                   help='periods of the default trajectory in each GPC horizon run '
                        f'(default {HORIZON_STEPS}, 0 = the whole trajectory; long '
                        'horizons are slow)')
    p.add_argument('--ros-duration', type=float, default=20.0, metavar='S',
                   help='seconds of each real-time ROS loop run (default 20; 6 runs)')
    p.add_argument('--ros-quiet', type=float, default=None, metavar='PCT',
                   help='before each ROS loop run wait (up to 10 min) until other processes '
                        'keep the machine below PCT %% busy')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='ROS loop and soak: run the nodes as redpar-bringup --rt-priority N '
                        '(SCHED_FIFO where permitted, else nice; default 0: normal)')
    p.add_argument('--soak', type=float, default=None, metavar='S',
                   help='instead of the benchmarks: run the ROS loop S seconds (>= 600 for '
                        'the soak; separate processes, idc), RSS of each node every 10 s and '
                        'the rate per minute; merged as ros_soak')
    p.add_argument('--out', type=Path, default=Path('bench-results.json'), metavar='FILE',
                   help='results file, merged into when it exists (default '
                        './bench-results.json)')
    return p


def startup_error(args, check):
    """
    Return why a bench cannot start, or None: ``check(args)``'s, else ``args.out``'s.

    The results file is read before the runs, not after them (:func:`read_results`).
    """
    error = check(args)
    if error is None:
        try:
            read_results(args.out)
        except ResultsError as exc:
            error = str(exc)
    return error


def main(argv=None):
    """Entry point of ``redpar-bench``."""
    args = build_parser().parse_args(argv)
    error = startup_error(args, check_options)
    if error is not None:
        print(f'redpar-bench: error: {error}', file=sys.stderr)
        return 2
    n_calls = args.calls if args.calls is not None else (2000 if args.quick else 10000)
    parts = {args.only} if args.only else (
        {'model'} if args.quick else {'model', 'controllers', 'horizon', 'ros'})
    if args.soak is not None:
        return _soak(args)

    from redpar_ros.controllers import CONTROLLERS
    from redpar_ros.model import RobotModel

    model = RobotModel.default()
    info = machine_info()
    coretype = info['openblas_coretype']
    print('redpar-bench')
    print(f"  machine: {info['processor'] or info['machine']}, {info['cpu_count']} CPUs, "
          f"Python {info['python']}, numpy {info['numpy']}, "
          f"load average {info['load_average_1min']}")
    print('  OPENBLAS_CORETYPE: ' + (f'set ({coretype})' if coretype is not None else 'not set'))
    print(f'  sampling period: {PERIOD_US:.0f} us; {n_calls} timed calls per function over '
          f'{N_STATES} seeded states (|E| <= {MAX_RADIUS} m, |psi| <= {MAX_PSI} rad)')

    results = {'machine': info}
    skipped = {}

    if 'model' in parts:
        model_us, plant_us = bench_model(model, n_calls)
        results['model_us'] = model_us
        results['plant_step_us'] = plant_us
        print(_header('Model and plant'))
        print(_row('period (for scale)', {'median': PERIOD_US, 'p99': PERIOD_US}))
        for name, st in model_us.items():
            print(_row(f'model.{name}', st, TARGETS_US.get(name)))
        print(_row('plant step (RK4, 1 ms)', plant_us, TARGETS_US['plant_step']))

    if 'controllers' in parts:
        strategies = [s for s in ('idc', 'smc', 'gpc') if s in CONTROLLERS]
        strategies += sorted(set(CONTROLLERS) - set(strategies))
        print('\nController step (offline closed loop over the default trajectory)')
        steps, rtf, sk = bench_controllers(strategies, log=lambda m: print(m, flush=True))
        skipped.update(sk)
        if 'gpc' not in CONTROLLERS:
            skipped['gpc'] = 'not registered in redpar_ros.controllers.CONTROLLERS'
        results['controller_step_us'] = steps
        results['offline_realtime_factor'] = rtf
        print(_header('Controller step'))
        for strategy, modes in steps.items():
            for redundancy, st in modes.items():
                print(_row(f'{strategy}/{redundancy}', st,
                           *STEP_TARGETS_US.get(strategy.split('_')[0], (PERIOD_US, None))))
                if 'prepare_median' in st:
                    print(f"  {'  its prepare (off the path)':<36} {st['prepare_median']:10.1f} "
                          f"{st['prepare_p99']:10.1f}   ({st['prepared_steps']} steps prepared)")
        print('\n  offline real-time factor (min_energy runs, simulated s per wall s)')
        for strategy, factor in rtf.items():
            print(f'  {strategy:<36} {factor:10.2f} x')

    if 'horizon' in parts:
        span = (f'first {args.horizon_steps} periods' if args.horizon_steps
                else 'whole trajectory')
        print(f'\nGPC horizon scaling (anti_backlash, {span} of the default trajectory)')
        if 'gpc' in CONTROLLERS:
            hor, sk = bench_horizon(max_steps=args.horizon_steps,
                                    log=lambda m: print(m, flush=True))
            skipped.update(sk)
            if hor:
                results['gpc_horizon_us'] = hor
                print(_header('GPC step against the horizon N'))
                for n, st in hor.items():
                    print(_row(f'gpc N = {n}', st, *STEP_TARGETS_US['gpc']))
        else:
            skipped['gpc horizon'] = 'gpc not registered in redpar_ros.controllers.CONTROLLERS'
            print('  skipped: gpc is not registered')

    if 'ros' in parts:
        print(flush=True)
        try:
            import signal

            from redpar_ros.nodes import bench_loop
            signal.signal(signal.SIGTERM, bench_loop._terminate)  # children stopped on exit
        except ImportError as exc:  # no rclpy or message packages
            skipped['ros loop'] = f'needs rclpy ({exc})'
        else:
            results['ros_costs'] = bench_loop.costs(log=lambda m: print(m, flush=True))
            print(flush=True)
            loop = bench_loop.bench(duration=args.ros_duration, quiet=args.ros_quiet,
                                    log=lambda m: print(m, flush=True),
                                    rt_priority=args.rt_priority)
            results['ros_loop'] = {**loop, 'machine': bench_loop.machine_facts(),
                                   'targets': bench_loop.TARGETS}

    for what, why in skipped.items():
        print(f'  skipped {what}: {why}')
    return _write(args.out, results)


def _write(path, results):
    """Merge into ``path``; exit code 0, or 2 with one line when it cannot be."""
    try:
        write_results(path, results)
    except ResultsError as exc:
        print(f'redpar-bench: error: {exc}', file=sys.stderr)
        return 2
    print(f'\nresults merged into {Path(path).resolve()}')
    return 0


def _soak(args):
    """``--soak S``: the ROS loop for S seconds (:func:`redpar_ros.nodes.bench_loop.soak`)."""
    try:
        from redpar_ros.nodes import bench_loop
    except ImportError as exc:
        print(f'redpar-bench: error: the soak needs rclpy ({exc})', file=sys.stderr)
        return 2
    import signal
    signal.signal(signal.SIGTERM, bench_loop._terminate)  # children stopped on exit
    out = bench_loop.soak(args.soak, log=lambda m: print(m, flush=True),
                          rt_priority=args.rt_priority)
    return _write(args.out, {'ros_soak': out})


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
