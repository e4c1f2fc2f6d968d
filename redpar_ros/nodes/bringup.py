"""
``redpar-bringup``: start the plant, the controller and the trajectory publisher.

Each node runs as its own process (``python -m redpar_ros.nodes.<node>``) with
its params file from the package's ``config/``, then the ``--params-file``
files given, then the options below as ``-p`` overrides. SIGINT and SIGTERM are
forwarded to every node; the run ends when the plant exits (``--duration``)
or on a signal, and the exit code is 0 when every node stopped cleanly.
``--composed`` runs the three nodes in this process on one executor instead
(cheaper at 1 kHz: one interpreter, one executor thread); in real time the
plant then hands each state straight to the controller and the controller each
command to the plant, in the same thread (like rclcpp's intra-process
communication; every message is still published), unless
``--no-intra-process``. ``--record FILE`` also
starts the ``recorder`` (always as a process) when it is installed, and the
loop waits for it: the plant's step 0 and (real time) the trajectory's time
line and the controller's first answer wait until the recorder's readers have
matched their writers (``wait_for_subscribers``), so the recording has the
whole run (and in real time, recording or not, the motion starts only
``start_delay`` after the controller's first answer: ``wait_for_controller``);
a recorder that exits before the run ends (it cannot write its file) stops the
run, exit code 1. Every
node spins rclpy's ``EventsExecutor`` (``REDPAR_EXECUTOR=single`` for the
``SingleThreadedExecutor``).

``--rt-priority N`` (2-99) protects the loop from other processes: the plant and the
controller (or the composed process) run with ``SCHED_FIFO`` priority N, the
trajectory publisher with N - 1 (nice -10 and -5 where SCHED_FIFO is not
permitted; nothing, with a warning in the node's log, where neither is); the
recorder keeps the normal policy, below them.

Options are checked before anything starts (a usage error, exit code 2): an
``--rt-priority`` outside 2-99 (0, the default, is normal scheduling), a
``--params-file`` that does not exist. A params file rcl cannot parse is one
FATAL line from each node (composed: ``redpar-bringup: cannot start: ...``), exit
code 1.

Examples::

    redpar-bringup --mode lockstep --strategy smc --duration 3.4 --record run.mcap
    redpar-bringup --composed --strategy gpc
"""

import argparse
import importlib.util
import os
import re
import signal
import subprocess
import sys
import time

from redpar_ros import config_path

NODES = ('plant_simulator', 'controller', 'trajectory_publisher')
PRIORITY_ENV = 'REDPAR_RT_PRIORITY'  # common.PRIORITY_ENV (not imported: no rclpy here)
PUBLICATION_MODE_ENV = 'RMW_FASTRTPS_PUBLICATION_MODE'  # common.PUBLICATION_MODE_ENV (idem)


def _rt_priority(text):
    """``--rt-priority``: 0 (normal scheduling) or a SCHED_FIFO priority 2-99."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected an integer, got {text!r}') from None
    if n != 0 and not 2 <= n <= 99:
        raise argparse.ArgumentTypeError(
            f'expected a SCHED_FIFO priority 2-99 (or 0: normal scheduling), got {n}')
    return n


def _params_file(text):
    """``--params-file``: a file that exists and can be read (rcl parses it, in each node)."""
    if not os.path.isfile(text):
        why = 'is a directory' if os.path.isdir(text) else 'no such file'
        raise argparse.ArgumentTypeError(f'{text}: {why}')
    if not os.access(text, os.R_OK):
        raise argparse.ArgumentTypeError(f'{text}: not readable')
    return text


def _rcl_message(exc):
    """Return an rcl error's text without rcl's source locations (", at /project/...:271")."""
    return ' '.join(re.sub(r',? at \S+:\d+', '', str(exc)).split())


def build_parser():
    """Build the command-line options of ``redpar-bringup``."""
    p = argparse.ArgumentParser(prog='redpar-bringup', description=__doc__.strip().split('\n')[0])
    p.add_argument('--mode', choices=('realtime', 'lockstep'), default='realtime',
                   help="plant mode; lockstep runs every node on the plant's /clock")
    p.add_argument('--strategy', default=None, help='control law (gpc, idc, smc)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help='simulated seconds, then stop (default: until SIGINT)')
    p.add_argument('--params-file', action='append', default=[], metavar='FILE',
                   type=_params_file,
                   help='extra ROS params file for every node (repeatable)')
    p.add_argument('--record', default=None, metavar='FILE',
                   help='record to this MCAP file (an existing one is refused, as by '
                        'ros2 bag record, unless --overwrite)')
    p.add_argument('--overwrite', action='store_true',
                   help="--record: replace an existing file (the recorder's overwrite:=true)")
    p.add_argument('--composed', action='store_true',
                   help='run the nodes in this process on one executor')
    p.add_argument('--no-intra-process', action='store_true',
                   help='composed, real time: states and commands over DDS only (default: '
                        "delivered in-process too, like rclcpp's intra-process "
                        'communication, still published for every other reader)')
    p.add_argument('--wait-for-subscribers', type=int, default=None, metavar='N',
                   help='the plant takes its first step once /redpar/joint_states has N '
                        'subscriptions and their readers have matched (default with --record: '
                        '2, the controller and the recorder, so that the recording starts at '
                        'step 0, or 1 composed in real time, where the controller hears its '
                        'plant in-process; else 0); in real time the trajectory publisher '
                        'and the controller wait for their 2 with --record')
    p.add_argument('--rt-priority', type=_rt_priority, default=0, metavar='N',
                   help='SCHED_FIFO priority 2-99 of the plant and the controller (the '
                        'trajectory publisher N-1; nice -10/-5 where not permitted; '
                        'default 0: normal scheduling)')
    return p


def priorities(args):
    """``$REDPAR_RT_PRIORITY`` of each node (``N:NICE``), or {} without ``--rt-priority``."""
    n = max(0, min(int(args.rt_priority or 0), 99))
    if n <= 0:
        return {}
    return {'plant_simulator': f'{n}:-10', 'controller': f'{n}:-10',
            'trajectory_publisher': f'{max(n - 1, 1)}:-5'}


def node_env(name, args):
    """Return the environment of node ``name``'s process (its priority, when asked for)."""
    env = dict(os.environ)
    env.pop(PRIORITY_ENV, None)  # the recorder and unlisted nodes: normal scheduling
    prio = priorities(args).get(name)
    if prio:
        env[PRIORITY_ENV] = prio
    return env


def node_arguments(name, args):
    """ROS arguments of node ``name`` for the options ``args``."""
    ros = ['--ros-args', '--params-file', str(config_path(f'{name}.yaml'))]
    for extra in args.params_file:
        ros += ['--params-file', str(extra)]
    params = []
    if args.mode == 'lockstep':
        params.append('use_sim_time:=true')
    if name == 'plant_simulator':
        params.append(f'mode:={args.mode}')
        if args.duration is not None:
            params.append(f'duration:={float(args.duration)}')
        wait = args.wait_for_subscribers
        if wait is None and args.record:  # the controller and the recorder; in-process,
            wait = 1 if in_process(args) else 2  # the controller hears its plant only
        if wait:
            params.append(f'wait_for_subscribers:={int(wait)}')
    elif name == 'controller':
        if args.strategy:
            params.append(f'strategy:={args.strategy}')
        if args.record and args.mode == 'realtime':  # the first answer waits for the
            params.append('wait_for_subscribers:=2')  # plant and the recorder
    elif name == 'trajectory_publisher' and args.mode == 'lockstep':
        params.append('start_delay:=0.0')  # lockstep runs equal redpar-sim's
    elif name == 'trajectory_publisher':  # real time: the motion waits for the
        params.append('wait_for_controller:=controller')  # controller's first answer
        if args.record:  # and the time line for the controller's and the recorder's readers
            params.append('wait_for_subscribers:=2')
    for p in params:
        ros += ['-p', p]
    return ros


def _recorder(args):
    if not args.record:
        return None
    if importlib.util.find_spec('redpar_ros.nodes.recorder') is None:
        print('redpar-bringup: no recorder installed, not recording', file=sys.stderr)
        args.record = None  # the nodes do not wait for it
        return None
    ros = ['--ros-args', '-p', f'output:={os.path.abspath(args.record)}']
    if args.overwrite:
        ros += ['-p', 'overwrite:=true']
    if args.mode == 'lockstep':
        ros += ['-p', 'use_sim_time:=true']
    return subprocess.Popen([sys.executable, '-m', 'redpar_ros.nodes.recorder', *ros],
                            start_new_session=True, env=node_env('recorder', args),
                            preexec_fn=_recorder_ahead if args.mode == 'lockstep' else None)


RECORDER_NICE = -5  # lockstep: the recorder's nice value (where permitted), the nodes' 0


def _recorder_ahead():
    """
    Schedule the recorder ahead of the nodes (lockstep).

    Runs in the recorder's process before it starts. A lockstep loop runs as fast as
    the CPU allows, its three nodes take both cores, and a recorder that stalls loses
    messages: Fast DDS drops what a stalled reader's shared-memory port cannot hold
    (20 stamps of every topic in one demo run here, the recorder's "192 dropped"). The
    loop can wait; the recording must not. In real time the recorder stays below the
    loop (``--rt-priority``). Not permitted: unchanged.
    """
    try:
        os.nice(RECORDER_NICE)
    except OSError:
        pass


def _stop(procs, sig=signal.SIGINT, timeout=10.0):
    """Signal every running child, wait, SIGKILL the stubborn ones; return exit codes."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(sig)
    end = time.monotonic() + timeout
    for proc in procs:
        try:
            proc.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return [proc.returncode for proc in procs]


def run_processes(args):
    """Start every node as a process; forward signals; return the exit code."""
    got = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, _f: got.append(s))
    recorder = _recorder(args)
    procs = [subprocess.Popen([sys.executable, '-m', f'redpar_ros.nodes.{n}',
                               *node_arguments(n, args)], start_new_session=True,
                              env=node_env(n, args))
             for n in NODES]
    while not got and all(p.poll() is None for p in procs) and not _recorder_died(recorder):
        time.sleep(0.05)  # until a signal, the end of the plant's duration, or a failure
    codes = _stop(procs, got[0] if got else signal.SIGINT)
    if recorder is not None:
        codes += _stop([recorder], got[0] if got else signal.SIGINT)
    for name, code in zip(NODES + ('recorder',), codes):
        if code != 0:
            print(f'redpar-bringup: {name} exited with {code}', file=sys.stderr)
    return 0 if all(c == 0 for c in codes) else 1


def _recorder_died(recorder):
    """
    Return whether the recorder asked for has exited while the nodes run.

    If so (the nodes would wait for its subscriptions for ever, and the run be lost):
    said, and the run ends.
    """
    if recorder is None or recorder.poll() is None:
        return False
    print(f'redpar-bringup: the recorder exited with {recorder.returncode} before the run '
          'ended: stopping (nothing is recorded; the nodes wait for the recorder with '
          '--record)', file=sys.stderr)
    return True


def _watch_recorder(recorder, stop, finished, period=0.1):
    """
    Start a thread that ends the spin once the recorder has died (composed).

    Composed: a thread that appends to ``stop`` (ends the spin) once the recorder has
    died before ``finished`` (the plant's future) is done.
    """
    import threading

    def watch():
        while not stop and not finished.done():
            if _recorder_died(recorder):
                stop.append('recorder')
                return
            time.sleep(period)
    if recorder is not None:
        threading.Thread(target=watch, name='recorder-watch', daemon=True).start()


def in_process(args):
    """
    Return whether the options deliver states and commands in-process.

    In-process: composed, real time, not ``--no-intra-process``.
    """
    return args.composed and args.mode == 'realtime' and not args.no_intra_process


def publication_mode(args, environ=os.environ):
    """
    Return the ``RMW_FASTRTPS_PUBLICATION_MODE`` to set for a composed run, or None.

    Composed in real time with in-process delivery, the loop does not wait for
    DDS: the controller gets each state from the plant's own call, so each
    ``publish`` only feeds the other readers (the recorder, tools). Then the
    asynchronous mode, in which ``publish`` queues the sample and Fast DDS's
    own thread sends it, takes the sending off the loop's one thread (A/B,
    2026-12-15, 20 s runs, composed idc: latency p99 0.249-0.304 against
    0.254-0.320 ms in 5 pairs, median 0.125-0.132 against 0.130-0.151 ms;
    docs/realtime.md, Seventh round). Separate processes, whose states and
    commands go over DDS, keep the synchronous mode: there the queueing adds a
    thread hop to the path (separate idc p99 0.72 against 0.63 ms). A mode
    the user set is left as it is, and so is lockstep, whose loop goes over
    DDS.
    """
    if not in_process(args) or environ.get(PUBLICATION_MODE_ENV):
        return None
    return 'ASYNCHRONOUS'


def run_composed(args):
    """Run the three nodes in this process, on one executor (the nodes' ``EventsExecutor``)."""
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from redpar_ros.nodes.common import (
        drive_ticks,
        freeze_heap,
        init,
        make_executor,
        set_priority,
        spin,
        teardown,
    )
    from redpar_ros.nodes.controller import ControllerNode
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher

    recorder = _recorder(args)  # (before the mode is set: the recorder's own is the default)
    mode = publication_mode(args)
    if mode is not None:  # read when rclpy initialises rmw_fastrtps
        os.environ[PUBLICATION_MODE_ENV] = mode
    priority = None
    if priorities(args):  # before rclpy starts its threads
        priority = set_priority(*map(int, priorities(args)['plant_simulator'].split(':')))
    try:
        stop = init(name='redpar-bringup')
    except SystemExit:  # (init said why)
        if recorder is not None:
            _stop([recorder])
        raise
    nodes, executor = [], None
    try:
        executor = make_executor()
        for cls, name in zip((PlantSimulator, ControllerNode, TrajectoryPublisher), NODES):
            nodes.append(cls(cli_args=node_arguments(name, args)))
            executor.add_node(nodes[-1])
        if not args.no_intra_process and nodes[1].use_intra_process(nodes[0]):
            nodes[0].get_logger().info(
                'composed: states and commands delivered in-process'
                + (', DDS publication asynchronous' if mode is not None else ''))
        if priority is not None:
            nodes[0].get_logger().info(f'priority of the composed process: {priority}')
        _watch_recorder(recorder, stop, nodes[0].finished)
        freeze_heap()
        spin(executor, stop, nodes[0].finished, ticks=drive_ticks(*nodes))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError, ParameterException, _rclpy.RCLError) as exc:
        # (RCLError: ROS arguments rcl refuses, e.g. a params file it cannot parse)
        print(f'redpar-bringup: cannot start: {_rcl_message(exc)}', file=sys.stderr)
        return 1
    finally:
        teardown(executor, nodes)
        code = _stop([recorder])[0] if recorder is not None else 0
    if code != 0:
        print(f'redpar-bringup: recorder exited with {code}', file=sys.stderr)
    return 0 if code == 0 and 'recorder' not in stop else 1


def main(argv=None):
    """Entry point of ``redpar-bringup``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.record and not args.overwrite and os.path.lexists(args.record):
        parser.error(f'--record {args.record}: the file exists (not overwritten: remove it, '
                     'record to another file, or add --overwrite)')
    return run_composed(args) if args.composed else run_processes(args)


if __name__ == '__main__':
    sys.exit(main())
