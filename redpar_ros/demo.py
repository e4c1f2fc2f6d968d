"""
``make demo``: the main job, end to end over ROS 2.

For each strategy in turn it brings up the three nodes and the recorder
(``redpar-bringup --mode lockstep --record``: separate processes, on the
plant's /clock, so the runs are deterministic), runs the default trajectory,
then analyses the recordings (``redpar-analyze``), prints the comparison table
and says where the figures are.

``python -m redpar_ros.demo [--out DIR] [--mode lockstep|realtime] [--quick]``
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import time

__all__ = ['main']

RUNS = (('gpc', 'min_energy'), ('idc', 'min_energy'), ('smc', 'min_energy'),
        ('idc', 'anti_backlash'))


def _bringup(strategy, redundancy, mode, duration, record, env, log):
    """Run one bringup to completion; returns its exit code."""
    params = Path(record).with_suffix('.params.yaml')
    params.write_text(
        '/**:\n  ros__parameters:\n'
        f'    redundancy: {redundancy}\n')
    cmd = [sys.executable, '-m', 'redpar_ros.nodes.bringup', '--mode', mode,
           '--strategy', strategy, '--duration', f'{duration:g}', '--record', str(record),
           '--params-file', str(params)]
    with open(log, 'w') as fh:
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT)
        t0 = time.perf_counter()
        tty = sys.stdout.isatty()
        last = 0.0
        while proc.poll() is None:
            time.sleep(0.5)
            el = time.perf_counter() - t0
            if tty:
                print(f'\r    {strategy}/{redundancy}: running ({el:4.0f} s)', end='',
                      flush=True)
            elif el - last >= 5.0:
                last = el
                print(f'    {strategy}/{redundancy}: running ({el:.0f} s)', flush=True)
        print(f"{chr(13) if tty else ''}    {strategy}/{redundancy}: done in "
              f'{time.perf_counter() - t0:.0f} s  ', flush=True)
    return proc.returncode


ATTEMPTS = 3  # runs of a case whose recording came out incomplete
DEMO_DOMAINS = range(20, 50)  # claimed when ROS_DOMAIN_ID is not set (the tests use 50-99)


def demo_domain(environ):
    """
    Return the demo's ROS_DOMAIN_ID: the one set in ``environ``, else a free one.

    Without one in ``environ``: one of :data:`DEMO_DOMAINS` that no other run of this
    package holds (:func:`redpar_ros.domains.claim_domain`, held until this process
    ends), so that a demo beside a test session or another demo never sees their topics.
    """
    if environ.get('ROS_DOMAIN_ID', '').strip():
        return int(environ['ROS_DOMAIN_ID'])
    from redpar_ros.domains import claim_domain
    return claim_domain(DEMO_DOMAINS[0], ids=DEMO_DOMAINS)


def gaps(record, steps, dt_ns):
    """
    Return what an (otherwise readable) recording of a lockstep run lacks.

    A list of "topic: N of M stamps missing" (empty when complete).

    ``dt_ns``: the period [ns]. Every state of steps 0..``steps`` (joint states,
    platform state) and the
    reference and the command of steps 0..``steps`` - 1 must be there: a recorder
    that falls behind on a busy machine loses messages (Fast DDS drops what a
    stalled reader's shared-memory port cannot hold; the recorder counts them
    as dropped), and the figures of an incomplete run would differ.
    """
    import numpy as np
    from redpar_ros.recording import (
        read_run,
        REQUIRED_TOPICS,
        TOPIC_COMMAND,
        TOPIC_JOINT_STATES,
        TOPIC_PLATFORM_STATE,
        TOPIC_REFERENCE,
    )
    run = read_run(record, require=(*REQUIRED_TOPICS, TOPIC_PLATFORM_STATE))
    out = []
    for topic, stamps, last in ((TOPIC_JOINT_STATES, run.t_js_ns, steps),
                                (TOPIC_PLATFORM_STATE, run.t_state_ns, steps),
                                (TOPIC_REFERENCE, run.t_ref_ns, steps - 1),
                                (TOPIC_COMMAND, run.t_cmd_ns, steps - 1)):
        want = np.arange(last + 1, dtype=np.int64) * dt_ns
        missing = len(np.setdiff1d(want, stamps))
        if missing:
            out.append(f'{topic}: {missing} of {len(want)} stamps missing')
    return out


def main(argv=None):
    """Entry point of the demo."""
    p = argparse.ArgumentParser(prog='redpar-demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--out', type=Path, default=Path('out/demo'))
    p.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep')
    p.add_argument('--quick', action='store_true', help='idc only (for a smoke test)')
    args = p.parse_args(argv)
    from redpar_ros.trajectory import Trajectory
    traj = Trajectory.default()
    duration = traj.duration + 0.05
    steps = round(duration / traj.dt)  # the plant's steps: states 0..steps
    dt_ns = round(traj.dt * 1e9)
    args.out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(demo_domain(env))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    runs = RUNS[1:2] if args.quick else RUNS
    print(f'redpar_ros demo: {len(runs)} runs of the default trajectory '
          f'({traj.duration:.2f} s, {traj.length:.3f} m) over ROS 2 ({args.mode}), '
          f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}")
    t0 = time.perf_counter()
    files = []
    for i, (strategy, redundancy) in enumerate(runs, 1):
        print(f'[{i}/{len(runs)}] bring-up with {strategy.upper()}, {redundancy}, recording')
        record = args.out / f'{strategy}_{redundancy}.mcap'
        log = args.out / f'{strategy}_{redundancy}.log'
        for attempt in range(1, ATTEMPTS + 1):
            if record.exists():
                record.unlink()
            rc = _bringup(strategy, redundancy, args.mode, duration, record, env, log)
            if rc != 0 or not record.exists():
                print(f'redpar-demo: error: the {strategy} run failed (exit {rc}); see {log}',
                      file=sys.stderr)
                return 1
            lacking = gaps(record, steps, dt_ns) if args.mode == 'lockstep' else []
            if not lacking:
                break
            print(f"    the recording is incomplete ({'; '.join(lacking)}): the recorder "
                  f'fell behind on a busy machine (see {log})'
                  + (f'; running the case again ({attempt + 1}/{ATTEMPTS})'
                     if attempt < ATTEMPTS else ''), flush=True)
        else:
            print(f'redpar-demo: error: the {strategy}/{redundancy} recording was incomplete '
                  f'in {ATTEMPTS} runs; the machine is too busy to record every message',
                  file=sys.stderr)
            return 1
        files.append(record)
    print(f"[analysis] redpar-analyze {' '.join(str(f) for f in files)} --out {args.out}")
    from redpar_ros.analysis import analyze
    from redpar_ros.recording import RecordingError
    try:
        res = analyze(files, args.out)
    except RecordingError as exc:
        print(f'redpar-demo: error: {exc}', file=sys.stderr)
        return 1
    print()
    print(Path(res['comparison_md']).read_text())
    print(f"Figures (the paper's Fig. 4-12) in {args.out.resolve()}:")
    for name in sorted(res['figures']):
        print(f'  {name}')
    print(f"Metrics: {res['metrics_json']}; recordings: {args.out}/*.mcap "
          f'(ros2 bag info / rosbags / Foxglove read them)')
    print(f'Done in {time.perf_counter() - t0:.0f} s.')
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
