"""
The ROS loop at 1 kHz, measured: ``python -m redpar_ros.nodes.bench_loop`` (and the soak).

A benchmark, not a test: it starts ``redpar-bringup --mode realtime --record
FILE`` (the plant, the controller, the trajectory publisher and the
recorder), as separate processes and ``--composed``, for each strategy, lets
the loop run ``--duration`` seconds (20 by default) after ``--warmup`` (2 s),
and prints and returns what it measured. ``redpar-bench --only ros`` runs it
and merges the figures into ``bench-results.json`` as
``ros_loop.<separate|composed>.<strategy>``; ``--soak S`` runs the loop for S
seconds and samples the nodes' memory every 10 s (:func:`soak`).

What is measured, and how (docs/realtime.md has the discussion):

* An **observer** in this process subscribes to ``/redpar/joint_states`` and
  ``/redpar/command`` (raw, best effort, a history deep enough for the whole
  run) and is *not spun* while the loop runs: the messages wait in the DDS
  reader with their sample info, and are taken after the run. So the
  observer costs the loop only DDS's receive threads, and every message
  carries two DDS timestamps: ``source_timestamp`` (the writer's clock when
  it was published) and ``received_timestamp`` (when the observer's DDS
  reader got it). Both are the system clock of this machine.
* **Period**: the intervals between the plant's publications of consecutive
  states (``source_timestamp`` of ``/redpar/joint_states``). The header stamps
  are the plant's nominal time line ``t_start + k dt`` and cannot show jitter.
* **Late cycle** (``late_fraction``): a period k of the plant's time line
  (the stamps from the first to the last state of the window) is late when
  its state was never published (the plant caught it up in a later tick, or
  skipped it), or was published more than 1.5 periods after the previous
  state (``period > 1.5 ms``), or its command did not arrive before the
  plant's next step (deadline: ``header stamp + dt``; a later answer is
  applied one period late). Each part is also reported on its own.
* **Latency** (``latency_ms``): feedback-to-command, the publication of the
  command (``source_timestamp``) minus the publication of the state it
  answers (``source_timestamp`` of the joint state with the same header
  stamp): the state's transport to the controller and the controller's
  cycle. ``latency_arrival_ms`` uses the command's arrival at the observer
  instead (adds the return transport, ``return_transport_ms``);
  ``latency_from_stamp_ms`` is the command's publication minus the header
  stamp (it adds the plant's own tick delay, and is what the deadline
  compares with ``dt``).
* **CPU**: ``utime + stime`` of each process (``/proc/<pid>/stat``) over the
  window, in percent of one core: the plant, the controller, the trajectory
  publisher and the recorder (separate), or the one composed process and the
  recorder. The machine's busy time (cores x wall time minus the idle time of
  ``/proc/stat``: :func:`machine_busy`) minus ours is what other processes took
  meanwhile (``machine.others_cpu_percent``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from redpar_ros.domains import claim_domain, release_domain

STRATEGIES = ('gpc', 'idc', 'smc')
LAYOUTS = ('separate', 'composed')
LOOP_NODES = ('plant_simulator', 'controller', 'trajectory_publisher')
EXECUTORS = ('stock', 'single', 'events')
RATE_HZ = 1000.0
DT_NS = 1_000_000
LATE_FACTOR = 1.5  # a period longer than 1.5 dt is late (the nodes' CycleStats rule)
DOMAINS = range(90, 100)
FLOOR_S = 10.0  # [s] of the machine's timer floor before a bench (timer_floor)
TARGETS = {'on_time': 0.999, 'latency_p99_ms': {'composed': 0.3, 'separate': 1.0}}
SOAK_SAMPLE_S = 10.0
CLK_TCK = os.sysconf('SC_CLK_TCK')
TOPIC_JOINT_STATES, TOPIC_COMMAND = '/redpar/joint_states', '/redpar/command'
# The children get SIGTERM when the bench dies (bringup forwards it to the nodes): no orphans.
DIE_WITH_PARENT = ('import ctypes, os, signal, sys; ctypes.CDLL(None).prctl(1, signal.SIGTERM); '
                   'os.execv(sys.executable, [sys.executable] + sys.argv[1:])')
PARAMS = """\
# redpar-bench (ros loop): keep the trajectory moving for the whole run
trajectory_publisher:
  ros__parameters:
    loop: true
"""

# What the tests give a loaded machine: 100 periods before the plant cuts the torque and
# the controller calls its feedback stale (defaults: 10).
TOLERANT = {'plant_simulator': {'command_timeout': 0.1}, 'controller': {'feedback_timeout': 0.1}}

__all__ = ['measure', 'soak', 'loop_metrics', 'machine_facts', 'main']


# ------------------------------------------------------------------------ machine
def cpu_seconds(pid):
    """Return utime + stime of process ``pid`` [s] (all its threads), or None when it is gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rss_mb(pid):
    """Resident set size of ``pid`` [MiB], or None."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def machine_busy():
    """
    Return (busy, total) CPU seconds of the machine, all cores.

    Differences of two calls give how busy it was in between.

    ``total`` is the number of cores times ``CLOCK_MONOTONIC``; ``busy`` is ``total``
    minus the idle and iowait time of ``/proc/stat``. Not the sum of its user, system,
    irq... fields: the kernel samples those at its scheduler tick, and a 1 kHz loop
    aliases with the tick. A process busy 0.3 ms of every 1 ms (34 % of a core by its
    own ``/proc/<pid>/stat``) showed as 1.6 % and as 101 % machine-busy in two 5 s
    runs here, while the idle time (accounted exactly by the tickless kernel) gave 35 %,
    as the sum over every process did. ``test/test_bench_loop.py`` checks it against
    that sum.
    """
    with open('/proc/stat') as f:
        v = [int(x) for x in f.readline().split()[1:]]
    total = (os.cpu_count() or 1) * time.monotonic()
    idle = (v[3] + (v[4] if len(v) > 4 else 0)) / CLK_TCK
    return total - idle, total


def machine_facts():
    """Cores, CPU model, kernel, load averages, Python and the RMW."""
    model = ''
    try:
        with open('/proc/cpuinfo') as f:
            model = next((ln.split(':', 1)[1].strip() for ln in f if ln.startswith('model name')),
                         '')
    except OSError:
        pass
    return {'cpu_count': os.cpu_count(), 'cpu_model': model, 'kernel': platform.release(),
            'python': platform.python_version(),
            'rmw': os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp (default)'),
            'load_average': [round(x, 2) for x in os.getloadavg()]}


FLOOR_LATE_S = 0.5e-3
"""A wake-up later than this misses the loop's on-time rule (a period > 1.5 dt)."""


FLOOR_WORK_S = 0.5e-3
"""[s] the fixed work per period of the second floor (about the composed idc loop's)."""


def timer_floor(duration=10.0, rt_priority=0, dt=1e-3, work=0.0):
    """
    Measure what this machine allows a 1 kHz loop: a sleep loop, nothing else in it.

    A child process (with ``rt_priority`` as the plant gets it, SCHED_FIFO
    when permitted) sleeps to absolute deadlines ``dt`` apart for
    ``duration`` s and records how late it wakes. No program can be on time
    more often than this on the machine (a C loop with ``clock_nanosleep``
    measured about the same here: docs/realtime.md), so it is the ceiling
    for the loop's on-time share. Returns ``late_fraction`` (wake-ups more
    than 0.5 ms late), ``lateness_ms`` (median, p99, p99.9, max), the
    priority set and the load average.

    ``work`` [s] > 0: after each wake-up the loop also does a fixed piece of
    pure-Python work, calibrated in the child to take ``work`` s (median),
    so that it is the floor of a CPU-bound loop: a wake-up is then also late
    when the work before it overran, which the bare loop cannot see. The
    hypervisor can slow the vCPU down for seconds: the same work took twice
    its time in a composed run's slow seconds (docs/realtime.md, Eighth
    round). Adds ``work_ms`` (median, p99, max), ``slow_fraction`` (periods
    whose work took more than 1.5 times its median) and ``work_iterations``.
    """
    code = (
        'import json, sys, time\n'
        'from redpar_ros.nodes.common import set_priority\n'
        f"prio = set_priority({int(rt_priority)}) if {int(rt_priority)} else 'none'\n"
        f'dt, n, work = {dt!r}, {max(int(duration / dt), 100)}, {float(work)!r}\n'
        'def spin(m):\n'
        '    s = 0.0\n'
        '    for i in range(m):\n'
        '        s += i * 0.5\n'
        '    return s\n'
        'm = 1000 if work > 0 else 0\n'
        'for _ in range(3 if m else 0):  # calibrate: iterations that take work s\n'
        '    ts = []\n'
        '    for _ in range(21):\n'
        '        t0 = time.perf_counter(); spin(m); ts.append(time.perf_counter() - t0)\n'
        '    m = max(1, int(m * work / sorted(ts)[10]))\n'
        'late, works = [], []\n'
        't = time.monotonic() + dt\n'
        'for _ in range(n):\n'
        '    r = t - time.monotonic()\n'
        '    if r > 0:\n'
        '        time.sleep(r)\n'
        '    late.append(time.monotonic() - t)\n'
        '    if m:\n'
        '        t0 = time.perf_counter(); spin(m); works.append(time.perf_counter() - t0)\n'
        '    t += dt\n'
        "print(json.dumps({'late': late, 'works': works, 'm': m, 'priority': prio}))\n")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=duration * 3 + 30)
    data = json.loads(out.stdout)
    late = np.sort(np.asarray(data['late']))
    q = lambda p: round(float(np.quantile(late, p)) * 1e3, 3)  # noqa: E731
    result = {'duration_s': duration, 'priority': data['priority'],
              'late_fraction': round(float(np.mean(late > FLOOR_LATE_S)), 5),
              'lateness_ms': {'median': q(0.5), 'p99': q(0.99), 'p99.9': q(0.999),
                              'max': round(float(late[-1]) * 1e3, 3)},
              'load_average': [round(x, 2) for x in os.getloadavg()]}
    if data['works']:
        w = np.asarray(data['works'])
        med = float(np.median(w))
        result.update(work_ms={'median': round(med * 1e3, 3),
                               'p99': round(float(np.quantile(w, 0.99)) * 1e3, 3),
                               'max': round(float(w.max()) * 1e3, 3)},
                      slow_fraction=round(float(np.mean(w > 1.5 * med)), 5),
                      work_iterations=int(data['m']))
    return result


def floor_text(f):
    """One line on :func:`timer_floor`'s result."""
    lat = f['lateness_ms']
    what = 'bare 1 kHz sleep loop'
    if 'work_ms' in f:
        what = f"1 kHz loop with {f['work_ms']['median']:.2f} ms of fixed Python work"
    text = (f"machine floor ({what}, priority {f['priority']}, "
            f"{f['duration_s']:g} s): {100 * f['late_fraction']:.2f} % of wake-ups > 0.5 ms "
            f"late (lateness median {lat['median']:.3f}, p99 {lat['p99']:.3f}, p99.9 "
            f"{lat['p99.9']:.3f}, max {lat['max']:.2f} ms)")
    if 'work_ms' in f:
        return text + (f"; the work took > 1.5x its median in {100 * f['slow_fraction']:.2f} "
                       f"% of periods (p99 {f['work_ms']['p99']:.3f}, max "
                       f"{f['work_ms']['max']:.2f} ms): a loop with this work cannot be on "
                       f"time more than {100 * (1 - f['late_fraction']):.2f} %")
    return text + f": the on-time share cannot exceed {100 * (1 - f['late_fraction']):.2f} %"


def wait_quiet(limit_percent, max_wait, log=print, sample=2.0):
    """
    Wait until other processes keep the machine below ``limit_percent`` busy.

    Busy of all cores, sampled over ``sample`` s. Waits at most ``max_wait`` s;
    returns the last figure.
    """
    end = time.monotonic() + max_wait
    while True:
        b0 = machine_busy()
        time.sleep(sample)
        b1 = machine_busy()
        busy = 100.0 * (b1[0] - b0[0]) / max(b1[1] - b0[1], 1e-9)
        if busy <= limit_percent or time.monotonic() >= end:
            return round(busy, 1)
        log(f'  waiting for a quieter machine: {busy:.0f} % busy (limit {limit_percent:g} %)')
        time.sleep(10.0)


def _node_name(cmdline):
    for i, arg in enumerate(cmdline):
        if arg == '-m' and i + 1 < len(cmdline) and cmdline[i + 1].startswith('redpar_ros.nodes.'):
            return cmdline[i + 1].rsplit('.', 1)[1]
    return None


def node_processes(root):
    """``{name: pid}`` of the nodes under process ``root`` (bringup and its children)."""
    out = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as f:
                ppid = int(f.read().rsplit(')', 1)[1].split()[1])
            if ppid != root:
                continue
            with open(f'/proc/{entry}/cmdline', 'rb') as f:
                cmd = f.read().decode(errors='replace').split('\0')
        except (OSError, ValueError, IndexError):
            continue
        name = _node_name(cmd)
        if name:
            out[name] = int(entry)
    return out


def ros_env(domain):
    """Environment of an isolated ROS graph on ``domain`` (this machine only)."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=env.get('AMENT_PREFIX_PATH') or sys.prefix,
               PYTHONUNBUFFERED='1')
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


# ------------------------------------------------------------------------ observer
class Observer:
    """
    Raw subscriptions to loop topics, drained by a thread; one to /diagnostics, spun.

    The loop topics' messages are taken with their DDS sample info every
    ``drain`` seconds, not by an executor: the subscriptions' DDS history
    holds them meanwhile (Fast DDS caps a reader's history at 5000 samples
    whatever the depth, so they cannot wait for the end of a long run), and
    the timestamps are DDS's own, independent of when they are taken.
    ``topics``: topic -> keep the serialized messages too (:meth:`messages`).
    """

    def __init__(self, domain, depth=4000, topics=None, drain=0.2):
        from diagnostic_msgs.msg import DiagnosticArray
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from redpar_ros.nodes.recorder import leading_stamp_ns
        from sensor_msgs.msg import JointState
        self._stamp = leading_stamp_ns
        if topics is None:
            topics = {TOPIC_JOINT_STATES: False, TOPIC_COMMAND: False}
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.deferred = rclpy.create_node('bench_observer', context=self.context,
                                          start_parameter_services=False)
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.subs = {t: self.deferred.create_subscription(JointState, t, lambda _m: None, qos,
                                                          raw=True) for t in topics}
        self.keep = dict(topics)
        self.rows = {t: [] for t in topics}
        self.data = {t: [] for t in topics}
        self.node = rclpy.create_node('bench_diagnostics', context=self.context,
                                      start_parameter_services=False)
        self.lock, self.diag = threading.Lock(), {}
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                      QoSProfile(depth=100))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        self.drainer = threading.Thread(target=self._drain, args=(drain,), daemon=True)
        self.drainer.start()

    def _spin(self):
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                break

    def _drain(self, period):
        while not self._stop.wait(period):
            self._take_all()

    def _take_all(self):
        for topic, sub in self.subs.items():
            rows, keep = [], self.keep[topic]
            with self.lock:
                try:
                    with sub.handle:
                        while True:
                            got = sub.handle.take_message(sub.msg_type, True)
                            if got is None:
                                break
                            data, info = got
                            stamp = self._stamp(data)
                            if stamp is not None:
                                rows.append((stamp, info['source_timestamp'],
                                             info['received_timestamp']))
                                if keep:
                                    self.data[topic].append(data)
                except Exception:  # noqa: BLE001 - destroyed while shutting down
                    return
                self.rows[topic].extend(rows)

    def _on_diag(self, msg):
        with self.lock:
            for st in msg.status:
                self.diag[st.name.split('/', 1)[-1]] = (
                    time.monotonic(), st.level, st.message, {kv.key: kv.value for kv in st.values})

    def diagnostics(self, node):
        """(monotonic time, level, message, values) of ``node``'s last status, or None."""
        with self.lock:
            return self.diag.get(node)

    def take(self, topic):
        """Every message of ``topic`` so far: (stamp [ns], source ns, received ns) rows."""
        self._take_all()
        with self.lock:
            return np.array(self.rows[topic], dtype=np.int64).reshape(-1, 3)

    def messages(self, topic):
        """Return the serialized messages of a ``keep`` topic so far, in :meth:`take`'s order."""
        self._take_all()
        with self.lock:
            return list(self.data[topic])

    def discard(self):
        """Forget what was taken so far."""
        self._take_all()
        with self.lock:
            for topic in self.rows:
                self.rows[topic], self.data[topic] = [], []

    def close(self):
        self._stop.set()
        self.drainer.join(2.0)
        self.thread.join(2.0)
        self.executor.shutdown(0.5)
        self.deferred.destroy_node()
        self.node.destroy_node()
        self.context.try_shutdown()


# ------------------------------------------------------------------------ runner
class GcWatch:
    """Counts the garbage collections of this process and times their pauses."""

    def __init__(self):
        import gc
        self.gc, self.t0 = gc, {}
        self.count, self.total, self.max = [0, 0, 0], [0.0] * 3, [0.0] * 3
        gc.callbacks.append(self)

    def __call__(self, phase, info):
        gen = info['generation']
        if phase == 'start':
            self.t0[gen] = time.perf_counter()
        elif gen in self.t0:
            pause = time.perf_counter() - self.t0.pop(gen)
            self.count[gen] += 1
            self.total[gen] += pause
            self.max[gen] = max(self.max[gen], pause)

    def summary(self, wall):
        return {f'gen{g}': {'per_s': round(self.count[g] / wall, 2),
                            'mean_ms': round(1e3 * self.total[g] / max(self.count[g], 1), 4),
                            'max_ms': round(1e3 * self.max[g], 3)} for g in range(3)}


def make_executor(kind, context=None):
    """Make rclpy's ``SingleThreadedExecutor`` (``single``) or ``EventsExecutor`` (``events``)."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


def run_nodes(names, executor='single', strategy=None, params_files=(), stats=None):
    """
    Run the loop nodes ``names`` in this process on one executor, until SIGINT/SIGTERM.

    The nodes get the arguments ``redpar-bringup --mode realtime`` gives them
    (:func:`redpar_ros.nodes.bringup.node_arguments`). ``single`` spins like
    ``rclpy.spin``; ``events`` with ``spin_once(timeout_sec=0.1)`` in a loop,
    so that Python's signal handling runs between callbacks
    (``EventsExecutor.spin()`` never returns to the interpreter and so
    ignores SIGINT). ``stats``: a JSON file written
    at exit with the garbage collections and their pauses, before the teardown
    (which, like every node's here, is bounded: :func:`common.bounded_teardown`).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from redpar_ros.nodes import bringup
    from redpar_ros.nodes.common import teardown
    from redpar_ros.nodes.controller import ControllerNode
    from redpar_ros.nodes.plant_simulator import PlantSimulator
    from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher

    classes = {'plant_simulator': PlantSimulator, 'controller': ControllerNode,
               'trajectory_publisher': TrajectoryPublisher}
    argv = ['--mode', 'realtime'] + (['--strategy', strategy] if strategy else [])
    for f in params_files:
        argv += ['--params-file', str(f)]
    args = bringup.build_parser().parse_args(argv)
    rclpy.init()
    watch, nodes, t0 = GcWatch(), [], time.monotonic()
    ex = make_executor(executor)
    try:
        for name in names:
            nodes.append(classes[name](cli_args=bringup.node_arguments(name, args)))
            ex.add_node(nodes[-1])
        if executor == 'events':
            while rclpy.ok():
                ex.spin_once(timeout_sec=0.1)
        else:
            ex.spin()  # what rclpy.spin() does (spin_once with a timeout adds a timer)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        wall = time.monotonic() - t0
        if stats:  # first: a teardown that hangs ends the process (below)
            Path(stats).write_text(json.dumps({'executor': executor, 'nodes': list(names),
                                               'gc': watch.summary(wall)}, indent=1))
        teardown(ex, nodes)
    return 0


# ------------------------------------------------------------------------ costs
def _per_call_us(fn, n, warmup=50, pace=0.0):
    """
    Return the median and p99 [us] of ``fn()`` timed call by call.

    ``pace`` s of sleep between calls: a 1 kHz loop's caches and CPU state, not a
    tight loop's.
    """
    for _ in range(warmup):
        fn()
    t = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        if pace:
            time.sleep(pace)
        t0 = clock()
        fn()
        t[i] = clock() - t0
    t *= 1e-3
    return {'median': round(float(np.median(t)), 2), 'p99': round(float(np.percentile(t, 99)), 2)}


def _both(fn, n):
    """Tight-loop figures and paced ones (0.5 ms of sleep before each call)."""
    out = _per_call_us(fn, n)
    paced = _per_call_us(fn, max(200, n // 4), warmup=10, pace=0.0005)
    out.update(paced_median=paced['median'], paced_p99=paced['p99'])
    return out


def _transient_kib(fn, n=50, kept_calls=2000):
    """
    Return the peak memory a call allocates and frees again, and what stays allocated.

    The peak a call allocates and frees again [KiB] (median over ``n`` calls), and
    what stays allocated per call over ``kept_calls`` calls after a warm-up [bytes].
    """
    import tracemalloc
    for _ in range(200):
        fn()
    tracemalloc.start()
    peaks = []
    for _ in range(n):
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        fn()
        peaks.append(tracemalloc.get_traced_memory()[1] - before)
    start = tracemalloc.get_traced_memory()[0]
    for _ in range(kept_calls):
        fn()
    kept = (tracemalloc.get_traced_memory()[0] - start) / kept_calls
    tracemalloc.stop()
    return {'transient_kib': round(float(np.median(peaks)) / 1024, 2),
            'kept_bytes': round(kept, 2)}


def _ping_pong(executor, domain, seconds=4.0):
    """
    Measure the CPU per loop cycle of rclpy alone.

    A 1 kHz timer publishes a state, a second node answers it, the first takes the
    answer (three callbacks, no work; the nodes' QoS, event handlers and parameter
    services). Returns cycles/s, CPU us per cycle, latency.
    """
    import rclpy
    from redpar_ros.nodes.common import (
        DRIVE_NAMES,
        joint_state_encoder,
        loop_publisher,
        loop_subscription,
        steady_clock,
    )
    from sensor_msgs.msg import JointState
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        a = rclpy.create_node('bench_plant', context=ctx)
        b = rclpy.create_node('bench_controller', context=ctx)
        enc, enc_c = joint_state_encoder(DRIVE_NAMES), joint_state_encoder(
            DRIVE_NAMES, ('effort',))
        pub_s = loop_publisher(a, JointState, '/bench/joint_states')
        pub_c = loop_publisher(b, JointState, '/bench/command')
        zeros12, zeros4, st, lat = np.zeros(12), np.zeros(4), {'k': 0, 'sent': 0.0}, []

        def tick():
            st['k'] += 1
            st['sent'] = time.perf_counter()
            pub_s.publish(enc(st['k'], zeros12))
        a.create_timer(0.001, tick, clock=steady_clock())
        loop_subscription(b, JointState, '/bench/joint_states',
                          lambda raw: pub_c.publish(enc_c(1, zeros4)), raw=True)
        loop_subscription(a, JointState, '/bench/command',
                          lambda raw: lat.append(time.perf_counter() - st['sent']), raw=True)
        ex = make_executor(executor, ctx)
        ex.add_node(a)
        ex.add_node(b)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
        lat.clear()
        k0, c0, w0 = st['k'], time.process_time(), time.monotonic()
        end = w0 + seconds
        while time.monotonic() < end:  # as the runner spins (single: as spin() does)
            ex.spin_once(timeout_sec=0.1) if executor == 'events' else ex.spin_once()
        w, cpu, n = time.monotonic() - w0, time.process_time() - c0, st['k'] - k0
        ex.shutdown(1.0) if executor != 'events' else None
        a.destroy_node()
        b.destroy_node()
    finally:
        ctx.try_shutdown()
    lat_ms = np.array(lat) * 1e3 if lat else np.full(1, np.nan)
    return {'cycles_per_s': round(n / w, 1), 'cpu_us_per_cycle': round(1e6 * cpu / max(n, 1), 1),
            'cpu_percent': round(100 * cpu / w, 1),
            'latency_ms': {'median': round(float(np.median(lat_ms)), 3),
                           'p99': round(float(np.percentile(lat_ms, 99)), 3)}}


def _gc_pauses(repeat=5):
    """Pause [ms] of a collection of each generation, and after ``gc.freeze()``."""
    import gc
    out = {'tracked_objects': len(gc.get_objects())}
    for label in ('', '_after_freeze'):
        for gen in (0, 1, 2):
            t = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                gc.collect(gen)
                t.append(time.perf_counter() - t0)
            out[f'gen{gen}{label}_ms'] = round(1e3 * float(np.median(t)), 3)
        if not label:
            gc.freeze()
    gc.unfreeze()
    return out


def costs(domain=None, n=2000, log=print):
    """
    Measure what one 1 kHz cycle costs, piece by piece, in this process.

    * rclpy alone (:func:`_ping_pong`): the CPU of one cycle's three callbacks
      without work, SingleThreadedExecutor against EventsExecutor;
    * message conversion: rclpy's deserialization of what the non-raw
      subscriptions take (the controller's joint states, the plant's command)
      and the nodes' checks, against a fixed-layout raw decoder (the bytes
      outside the stamp and the doubles compared with the template, the
      doubles read with ``np.frombuffer``), and the encoders;
    * the work: the plant's step, the controller's estimate + law per
      strategy, the reference re-sampling;
    * allocation: the memory a call allocates and frees (tracemalloc peak),
      and the pause of a garbage collection with the nodes built (and after
      ``gc.freeze()``).
    """
    import rclpy
    from rclpy.serialization import deserialize_message
    from redpar_ros.loop import ControlLoop, reference_window
    from redpar_ros.model import RobotModel
    from redpar_ros.nodes.common import (
        DRIVE_NAMES,
        feedback_from_msg,
        joint_state_encoder,
        joint_values,
        reference_encoder,
        reference_window_from_msg,
        ReferenceInput,
    )
    from redpar_ros.plant import Plant
    from redpar_ros.trajectory import Trajectory
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    own = domain is None
    if own:
        domain = claim_domain(ids=DOMAINS)
    dt = 0.001
    model, traj = RobotModel.default(), Trajectory.default(dt=dt)
    plant = Plant(model, dt=dt)
    plant.reset(traj.initial_pose)
    enc_js, enc_cmd = joint_state_encoder(DRIVE_NAMES), joint_state_encoder(DRIVE_NAMES,
                                                                            ('effort',))
    w = reference_window(traj, 500, 10)
    enc_ref = reference_encoder(len(w.t), dt)
    q, qd = plant.encoders()
    stamp = 1_700_000_000_000_000_000
    js_raw = enc_js(stamp, np.concatenate([q, qd, np.zeros(4)]))
    cmd_raw = enc_cmd(stamp, np.ones(4))
    ref_vals = np.concatenate([w.y.ravel(), w.ydot.ravel(), w.yddot.ravel()])
    ref_raw = enc_ref(stamp, ref_vals)
    js_msg, cmd_msg = deserialize_message(js_raw, JointState), deserialize_message(cmd_raw,
                                                                                   JointState)
    tpl = np.frombuffer(bytes(enc_js.template), np.uint8)
    fixed = np.ones(len(tpl), bool)
    fixed[4:12] = False  # the stamp
    for i in enc_js._idx:
        o = enc_js._base + 8 * int(i)
        fixed[o:o + 8] = False

    def raw_decode(raw):
        b = np.frombuffer(raw, np.uint8)
        if len(b) != len(tpl) or not np.array_equal(b[fixed], tpl[fixed]):
            raise ValueError('not the fixed layout')
        v = np.frombuffer(raw, '<f8', count=(len(raw) - enc_js._base) // 8,
                          offset=enc_js._base)[enc_js._idx]
        if not np.isfinite(v).all():
            raise ValueError('not finite')
        return v[:4], v[4:8], v[8:]

    log("costs of one cycle's pieces (us per call, median / p99; this process)")
    out = {'machine': machine_facts()}
    conv = {
        'deserialize /redpar/joint_states (rclpy, controller)':
            lambda: deserialize_message(js_raw, JointState),
        'feedback_from_msg (names, arrays, checks)': lambda: feedback_from_msg(js_msg,
                                                                               'encoders'),
        'deserialize /redpar/command (rclpy, plant)':
            lambda: deserialize_message(cmd_raw, JointState),
        'plant: joint_values of the command': lambda: joint_values(
            cmd_msg.name, DRIVE_NAMES, {'effort': cmd_msg.effort}, ('effort',)),
        'raw fixed-layout decode of a joint state (alternative)': lambda: raw_decode(js_raw),
        'encode joint state (FixedEncoder)': lambda: enc_js(stamp, np.zeros(12)),
        'encode command (FixedEncoder)': lambda: enc_cmd(stamp, np.zeros(4)),
        'encode reference, 11 points (FixedEncoder)': lambda: enc_ref(stamp, ref_vals),
        'parse reference (deserialize + reference_window_from_msg)':
            lambda: reference_window_from_msg(deserialize_message(ref_raw, JointTrajectory), dt),
    }
    out['conversion_us'] = {k: _both(f, n) for k, f in conv.items()}
    ri = ReferenceInput(dt, lambda *a: None)
    ri.put(ref_raw)
    ri.window(stamp, 11)
    work = {'plant step (RK4) + encoders': lambda: (plant.step(np.zeros(4)),
                                                    plant.reset(traj.initial_pose)),
            'reference re-sample at a feedback stamp (shift_window)':
                lambda: ri.window(stamp + 300_000, 11),
            'trajectory publisher: window + encode': lambda: enc_ref(stamp, np.concatenate(
                [(w := reference_window(traj, 700, 10)).y.ravel(), w.ydot.ravel(),
                 w.yddot.ravel()]))}
    alloc = {'plant step': lambda: (plant.step(np.zeros(4)), plant.reset(traj.initial_pose)),
             'deserialize joint state + feedback_from_msg': lambda: feedback_from_msg(
                 deserialize_message(js_raw, JointState), 'encoders'),
             'raw fixed-layout decode': lambda: raw_decode(js_raw)}
    for strategy in STRATEGIES:
        loop = ControlLoop(model, dt, strategy)
        p2 = Plant(model, dt=dt)
        p2.reset(traj.initial_pose)
        state = {'k': 0}

        def cycle(loop=loop, p2=p2, state=state):
            k = state['k'] = (state['k'] + 1) % 2000
            if k == 0:
                p2.reset(traj.initial_pose)
            win = reference_window(traj, k, 10)
            qq, qqd = p2.encoders()
            u = loop.step(loop.estimate(qq, qqd, guess=win.y[0]), win)
            p2.step(u)
        work[f'controller cycle {strategy} (estimate + law) + plant step'] = cycle
        alloc[f'controller cycle {strategy} + plant step'] = cycle
    X0 = np.concatenate([traj.initial_pose, [0.05, 0.0, 0.0]])
    predictor = ControlLoop(model, dt, 'idc')
    predictor.last_u = np.zeros(4)
    work.update({
        'Plant.reset': lambda: plant.reset(traj.initial_pose),
        'np.random.default_rng(seed) (inside Plant.reset)': lambda: np.random.default_rng(0)})
    if hasattr(predictor, 'predict'):  # the controller's answer to a late state
        work.update({'ControlLoop.predict(X, 1) (a late answer, 1 period)':
                     lambda: predictor.predict(X0, 1),
                     'ControlLoop.predict(X, 3)': lambda: predictor.predict(X0, 3)})
    out['work_us'] = {k: _both(f, min(n, 1000)) for k, f in work.items()}
    out['allocation_per_call'] = {k: _transient_kib(f) for k, f in alloc.items()}
    try:
        out['executor'] = {e: _ping_pong(e, domain) for e in ('single', 'events')}
        # the nodes built (no traffic): what a collection has to walk
        from redpar_ros.nodes.controller import ControllerNode
        from redpar_ros.nodes.plant_simulator import PlantSimulator
        from redpar_ros.nodes.trajectory_publisher import TrajectoryPublisher
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain)
        nodes = [cls(context=ctx) for cls in (PlantSimulator, ControllerNode,
                                              TrajectoryPublisher)]
        out['gc_with_nodes'] = _gc_pauses()
        for node in nodes:
            node.destroy_node()
        ctx.try_shutdown()
    finally:
        if own:
            release_domain(domain)
    log(f"  {'':<62} {'tight loop':>17} {'paced (1 kHz)':>17}")
    for part in ('conversion_us', 'work_us'):
        for k, v in out[part].items():
            log(f"  {k:<62} {v['median']:8.1f} {v['p99']:8.1f} {v['paced_median']:8.1f} "
                f"{v['paced_p99']:8.1f}")
    for k, v in out['allocation_per_call'].items():
        log(f"  allocates (and frees) per call: {k:<42} {v['transient_kib']:6.1f} KiB, "
            f"keeps {v['kept_bytes']:.0f} B")
    for e, v in out.get('executor', {}).items():
        log(f'  rclpy {e:<6} executor, 3 empty callbacks per 1 kHz cycle: '
            f"{v['cpu_us_per_cycle']:.0f} us CPU per cycle ({v['cpu_percent']:.0f} % of a core), "
            f"{v['cycles_per_s']:.0f} cycles/s, round trip {v['latency_ms']['median']:.3f} / "
            f"{v['latency_ms']['p99']:.3f} ms")
    g = out.get('gc_with_nodes')
    if g:
        log(f"  gc with the three nodes built ({g['tracked_objects']} tracked objects): "
            f"gen0 {g['gen0_ms']} ms, gen1 {g['gen1_ms']} ms, gen2 {g['gen2_ms']} ms; after "
            f"gc.freeze(): gen2 {g['gen2_after_freeze_ms']} ms")
    return out


# ------------------------------------------------------------------------ metrics
def _pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float('nan')


def loop_metrics(js, cmd, t0, t1, dt_ns=DT_NS):
    """
    Period, late cycles and latency of the loop from the observer's rows.

    Parameters
    ----------
    js, cmd : (n, 3) int64
        (header stamp, source timestamp, received timestamp) [ns] of the
        joint states and the commands.
    t0, t1 : int
        Window [ns] (system clock): states published in it count.
    dt_ns : int
        Period of the loop [ns].

    Returns
    -------
    dict
        ``period_ms`` {median, p99, max}; ``late_fraction`` and its parts
        ``late_period_fraction`` (published > 1.5 dt after the previous state),
        ``unpublished_fraction`` (a period whose state was never published),
        ``deadline_miss_fraction`` (published, but its command was published
        after ``stamp + dt`` or never); ``latency_ms`` {median, p99, max}
        (command publication - feedback publication), ``latency_arrival_ms``
        (the command's reception at the observer - feedback publication),
        ``latency_from_stamp_ms`` (command publication - header stamp),
        ``return_transport_ms`` (command reception - publication, at the
        observer); ``cycles`` (periods of the window), ``states``, ``rate_hz``.

    """
    js = js[(js[:, 1] >= t0) & (js[:, 1] <= t1)]
    js = js[np.argsort(js[:, 1], kind='stable')]
    _, first = np.unique(js[:, 0], return_index=True)  # one row per state (no duplicates)
    js = js[np.sort(first)]
    if len(js) < 2:
        raise RuntimeError(f'only {len(js)} states published in the window')
    period = np.diff(js[:, 1]) * 1e-6
    stamps = js[:, 0]
    k = (stamps - stamps.min()) // dt_ns
    n = int(k.max()) + 1  # periods of the plant's time line in the window
    published = np.zeros(n, bool)
    published[k] = True
    late_period = np.zeros(n, bool)
    late_period[k[1:]] = period > LATE_FACTOR * dt_ns * 1e-6
    # commands: the first publication of each stamp
    cmd = cmd[np.argsort(cmd[:, 1], kind='stable')]
    cs, ci = np.unique(cmd[:, 0], return_index=True)
    sent = dict(zip(cs.tolist(), cmd[ci, 1].tolist()))
    recv = dict(zip(cs.tolist(), cmd[ci, 2].tolist()))
    c_src = np.array([sent.get(s, -1) for s in stamps.tolist()], dtype=np.int64)
    c_rcv = np.array([recv.get(s, -1) for s in stamps.tolist()], dtype=np.int64)
    answered = c_src >= 0
    on_deadline = np.zeros(n, bool)
    on_deadline[k] = answered & (c_src <= stamps + dt_ns)
    late = ~published | late_period | ~on_deadline
    a = answered

    def stats(x):
        return {'median': _pct(x, 50), 'p99': _pct(x, 99),
                'max': float(np.max(x)) if len(x) else float('nan')}
    return {'period_ms': stats(period), 'late_fraction': float(late.mean()),
            'late_period_fraction': float(late_period.mean()),
            'unpublished_fraction': float((~published).mean()),
            'deadline_miss_fraction': float((published & ~on_deadline).mean()),
            'unanswered_fraction': float((~answered).mean()),
            'latency_ms': stats((c_src[a] - js[a, 1]) * 1e-6),
            'latency_arrival_ms': stats((c_rcv[a] - js[a, 1]) * 1e-6),
            'latency_from_stamp_ms': stats((c_src[a] - stamps[a]) * 1e-6),
            'return_transport_ms': stats((c_rcv[a] - c_src[a]) * 1e-6),
            'cycles': n, 'states': int(len(js)),
            'rate_hz': float((len(js) - 1) / ((js[-1, 1] - js[0, 1]) * 1e-9))}


# ------------------------------------------------------------------------ runs
class LoopRun:
    """
    The loop (and the recorder) in real time as child processes, stopped on exit.

    ``executor`` ``stock``: ``redpar-bringup --mode realtime [--composed]``, the
    shipped way. ``single`` or ``events``: this module's runner
    (:func:`run_nodes`) with rclpy's ``SingleThreadedExecutor`` or
    ``rclpy.experimental.EventsExecutor``, one process per node or all three
    in one (``composed``), and the recorder as its own process (as bringup
    does): the executor comparison.
    """

    def __init__(self, strategy, composed, domain, workdir, record=True, executor='stock',
                 params=None, rt_priority=0):
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        layout = 'composed' if composed else 'separate'
        tag = f'{layout}_{strategy}' + ('' if executor == 'stock' else f'_{executor}')
        text = PARAMS
        for node, values in (params or {}).items():  # {node: {name: value}} overrides
            text += f'{node}:\n  ros__parameters:\n' + ''.join(
                f'    {k}: {v}\n' for k, v in values.items())
        params = workdir / 'bench_params.yaml'
        params.write_text(text)
        self.record = workdir / f'{tag}.mcap'
        if record:  # a kept one of an earlier run in this workdir: the recorder refuses it
            self.record.unlink(missing_ok=True)
        self.composed, self.executor, self.env = composed, executor, ros_env(domain)
        self.stats = {}
        self.log = open(workdir / f'{tag}.log', 'w')
        self.procs = {}
        if executor == 'stock':
            cmd = [sys.executable, '-m', 'redpar_ros.nodes.bringup', '--mode', 'realtime',
                   '--strategy', strategy, '--params-file', str(params)]
            if record:
                cmd += ['--record', str(self.record)]
            if composed:
                cmd.append('--composed')
            if rt_priority:
                cmd += ['--rt-priority', str(int(rt_priority))]
            self._start('bringup', cmd)
            return
        if record:
            self._start('recorder', [sys.executable, '-m', 'redpar_ros.nodes.recorder',
                                     '--ros-args', '-p', f'output:={self.record}'])
        groups = [('composed', LOOP_NODES)] if composed else [(n, (n,)) for n in LOOP_NODES]
        for name, nodes in groups:
            self.stats[name] = workdir / f'{tag}_{name}.stats.json'
            self._start(name, [sys.executable, '-m', 'redpar_ros.nodes.bench_loop',
                               '--run-nodes', *nodes, '--executor', executor,
                               '--strategy', strategy, '--params-file', str(params),
                               '--stats', str(self.stats[name])])

    def _start(self, name, cmd):
        if sys.platform.startswith('linux') and cmd[:2] == [sys.executable, '-m']:
            cmd = [sys.executable, '-c', DIE_WITH_PARENT] + cmd[1:]
        self.procs[name] = subprocess.Popen(cmd, env=self.env, stdout=self.log,
                                            stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def proc(self):
        """Return the process whose exit means the run failed: bringup, composed or the plant."""
        return self.procs.get('bringup') or self.procs.get('composed') or self.procs[
            'plant_simulator']

    def alive(self):
        return all(p.poll() is None for p in self.procs.values())

    def pids(self):
        """{name: pid} of the node processes (composed: ``composed``), and the recorder."""
        if self.executor != 'stock':
            return {n: p.pid for n, p in self.procs.items()}
        root = self.procs['bringup'].pid
        found = node_processes(root)
        if self.composed:
            found['composed'] = root
        return found

    def stop(self, timeout=20.0):
        """SIGINT the nodes, then the recorder; return the first non-zero exit code (or 0)."""
        nodes = [n for n in self.procs if n != 'recorder']
        codes = []
        for stage in (nodes, [n for n in self.procs if n == 'recorder']):
            for n in stage:
                if self.procs[n].poll() is None:
                    self.procs[n].send_signal(signal.SIGINT)
            for n in stage:
                try:
                    self.procs[n].wait(timeout)
                except subprocess.TimeoutExpired:
                    os.killpg(self.procs[n].pid, signal.SIGKILL)
                    self.procs[n].wait()
                codes.append(self.procs[n].returncode)
        if not self.log.closed:
            self.log.close()
        return next((c for c in codes if c), 0)

    def runner_stats(self):
        """Return what the runners wrote at exit (GC collections and pauses), by process."""
        out = {}
        for name, path in self.stats.items():
            try:
                out[name] = json.loads(Path(path).read_text())
            except (OSError, ValueError):
                pass
        return out

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if any(p.poll() is None for p in self.procs.values()):
            # bringup's nodes run in their own sessions: find them before it goes
            nodes = node_processes(self.procs['bringup'].pid) if 'bringup' in self.procs \
                else {}
            try:
                self.stop(timeout=10.0)  # SIGINT: bringup forwards it to its nodes
            except Exception:  # noqa: BLE001 - then by force
                pass
            for pid in nodes.values():
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    pass
                p.wait()
        if not self.log.closed:
            self.log.close()


def _wait_running(obs, run, expected, timeout=60.0):
    """Until the plant applies commands and every expected node is up; raise otherwise."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not run.alive():
            codes = {n: p.returncode for n, p in run.procs.items() if p.poll() is not None}
            raise RuntimeError(f'exited at start-up: {codes} (log {run.log.name})')
        plant, ctrl = obs.diagnostics('plant_simulator'), obs.diagnostics('controller')
        if (plant and plant[3].get('command') == 'ok' and ctrl
                and int(ctrl[3].get('cycles', 0)) > 0
                and all(obs.diagnostics(n) for n in expected)):
            return
        time.sleep(0.1)
    raise RuntimeError('the loop did not start within %.0f s' % timeout)


def _cpu(pids):
    return {n: cpu_seconds(p) for n, p in pids.items()}


def measure(strategy, composed, duration=20.0, warmup=2.0, workdir=None, domain=None,
            record=True, executor='stock', log=print, rt_priority=0):
    """One run of the loop in real time; returns the figures (see the module docstring)."""
    own_lock = domain is None
    if own_lock:
        domain = claim_domain(ids=DOMAINS)
    workdir = Path(workdir or tempfile.mkdtemp(prefix='redpar_bench_'))
    layout = 'composed' if composed else 'separate'
    obs = Observer(domain)
    try:
        with LoopRun(strategy, composed, domain, workdir, record, executor,
                     rt_priority=rt_priority) as run:
            expected = ['trajectory_publisher'] + (['recorder'] if record else [])
            _wait_running(obs, run, expected)
            time.sleep(warmup)
            pids = run.pids()
            pids['observer (bench)'] = os.getpid()
            facts = machine_facts()
            c0, b0 = _cpu(pids), machine_busy()
            t0, m0 = time.time_ns(), time.monotonic()
            time.sleep(duration)
            t1, m1 = time.time_ns(), time.monotonic()
            c1, b1 = _cpu(pids), machine_busy()
            load = os.getloadavg()
            diag = {n: obs.diagnostics(n) for n in ('plant_simulator', 'controller',
                                                    'trajectory_publisher')}
            code = run.stop()
            gc_stats = run.runner_stats()
        js, cmd = obs.take(TOPIC_JOINT_STATES), obs.take(TOPIC_COMMAND)
    finally:
        obs.close()
        if own_lock:
            release_domain(domain)
    wall = m1 - m0
    out = loop_metrics(js, cmd, t0, t1)
    cpu = {n: round(100.0 * (c1[n] - c0[n]) / wall, 1) for n in pids
           if c0.get(n) is not None and c1.get(n) is not None}
    ours = sum(c1[n] - c0[n] for n in cpu)
    busy = b1[0] - b0[0]
    out.update(cpu_percent=cpu, duration_s=round(wall, 3), exit_code=code, executor=executor,
               rt_priority=rt_priority,
               machine={'cpu_count': facts['cpu_count'], 'load_average_start':
                        facts['load_average'], 'load_average_end': [round(x, 2) for x in load],
                        'busy_cpu_percent': round(100.0 * busy / wall, 1),
                        'others_cpu_percent': round(100.0 * (busy - ours) / wall, 1)})
    plant = diag['plant_simulator']
    if plant and 'plant stopped' in plant[2]:
        out['plant_fault'] = plant[2]  # e.g. the loop went unstable and left the workspace
    if plant:
        v = plant[3]
        out['plant_diagnostics'] = {k: v.get(k) for k in (
            'steps', 'answers in time', 'command timeouts', 'skipped periods', 'late cycles',
            'compute median [ms]', 'latency median [ms]', 'latency max [ms]')}
    ctrl = diag['controller']
    if ctrl:
        out['controller_diagnostics'] = {k: ctrl[3].get(k) for k in (
            'cycles', 'prepared cycles', 'compute median [ms]', 'compute max [ms]',
            'late cycles', 'gap fallbacks', 'late answers', 'longest feedback gap [ms]')}
    if gc_stats:
        out['runner'] = gc_stats
    out['recording'] = str(run.record) if record else None
    log(f'  {layout:<9} {strategy} ({executor}): {row(out)}')
    return out


def targets_met(layout, r):
    """Which targets one result meets: on time >= 99.9 %, p99 latency <= 0.3 / 1 ms."""
    return {'on_time': 1.0 - r['late_fraction'] >= TARGETS['on_time'],
            'latency_p99': r['latency_ms']['p99'] <= TARGETS['latency_p99_ms'][layout]}


def row(r):
    p, lat = r['period_ms'], r['latency_ms']
    cpu = ' '.join(f'{n}={v:.0f}%' for n, v in r['cpu_percent'].items())
    return (f"period {p['median']:.3f}/{p['p99']:.3f}/{p['max']:.2f} ms, late "
            f"{100 * r['late_fraction']:.2f} %, latency {lat['median']:.3f}/{lat['p99']:.3f} ms"
            f", cpu {cpu}, others {r['machine']['others_cpu_percent']:.0f}%")


def table(results):
    """Text table of ``{layout: {strategy: result}}``."""
    lines = [f"  {'layout':<9} {'law':<4} {'period ms med/p99/max':>22} {'late %':>7} "
             f"{'(per. unp. dl.)':>16} {'latency ms med/p99':>19} {'targets':>10}  cpu % / others"]
    for layout, per in results.items():
        for strategy, r in per.items():
            if 'failed' in r:
                lines.append(f"  {layout:<9} {strategy:<4} FAILED: {r['failed'][:100]}")
                continue
            p, lat = r['period_ms'], r['latency_ms']
            ok = targets_met(layout, r)
            mark = '/'.join('ok' if ok[k] else 'MISS' for k in ('on_time', 'latency_p99'))
            parts = '%.2f %.2f %.2f' % (100 * r['late_period_fraction'],
                                        100 * r['unpublished_fraction'],
                                        100 * r['deadline_miss_fraction'])
            cpu = ' '.join(f'{n[:5]}={v:.0f}' for n, v in r['cpu_percent'].items())
            lines.append(
                f"  {layout:<9} {strategy:<4} {p['median']:>7.3f}/{p['p99']:.3f}/{p['max']:6.2f}"
                f" {100 * r['late_fraction']:>7.2f} {parts:>16} "
                f"{lat['median']:>9.3f}/{lat['p99']:.3f} {mark:>10}  {cpu} / "
                f"{r['machine']['others_cpu_percent']:.0f}"
                + ('  PLANT STOPPED' if r.get('plant_fault') else ''))
    return '\n'.join(lines)


def bench(strategies=STRATEGIES, layouts=LAYOUTS, duration=20.0, warmup=2.0, workdir=None,
          keep=False, executor='stock', record=True, quiet=None, max_wait=600.0, log=print,
          rt_priority=0, floor=True):
    """
    Every layout x strategy; returns ``{layout: {strategy: result}}``.

    With ``floor``, first :func:`timer_floor` (``FLOOR_S`` s, at ``rt_priority``):
    its result is under the key ``floor``.

    ``executor`` may be a list (e.g. ``["stock", "events"]``): each configuration is
    then run with each executor in turn, so that they meet the same machine, and the
    result is ``{executor: {layout: {strategy: result}}}``. A run that fails (the loop
    does not start, the plant stops) is recorded as ``{"failed": reason}``.
    """
    executors = [executor] if isinstance(executor, str) else list(executor)
    results = {e: {} for e in executors}
    floor_result = timer_floor(FLOOR_S, rt_priority) if floor else None
    work_floor = timer_floor(FLOOR_S, rt_priority, work=FLOOR_WORK_S) if floor else None
    if floor_result is not None:
        log(floor_text(floor_result))
        log(floor_text(work_floor))
    domain = claim_domain(ids=DOMAINS)
    base = Path(workdir or tempfile.mkdtemp(prefix='redpar_bench_'))
    try:
        log(f'ROS loop at 1 kHz, real time, {duration:g} s per run after {warmup:g} s, '
            f"recorder {'on' if record else 'off'}, executor {', '.join(executors)} "
            f'(domain {domain}, files in {base})')
        for layout in layouts:
            for strategy in strategies:
                for ex in executors:
                    before = None
                    if quiet is not None:
                        before = wait_quiet(quiet, max_wait, log)
                    try:
                        r = measure(strategy, layout == 'composed', duration, warmup, base,
                                    domain=domain, record=record, executor=ex, log=log,
                                    rt_priority=rt_priority)
                    except RuntimeError as exc:
                        log(f'  {layout} {strategy} ({ex}): failed: {exc}')
                        r = {'failed': str(exc), 'executor': ex, 'machine': {
                            'load_average': [round(x, 2) for x in os.getloadavg()]}}
                    r['machine']['busy_before_percent'] = before
                    if not keep and r.get('recording'):
                        Path(r['recording']).unlink(missing_ok=True)
                        r['recording'] = None
                    results[ex].setdefault(layout, {})[strategy] = r
    finally:
        release_domain(domain)
    for ex in executors:
        if len(executors) > 1:
            log(f'executor {ex}:')
        log(table(results[ex]))
        if floor_result is not None:
            results[ex]['floor'] = floor_result
            results[ex]['floor_work'] = work_floor
    if floor_result is not None:
        log(floor_text(floor_result))
        log(floor_text(work_floor))
    return results[executors[0]] if isinstance(executor, str) else results


# ------------------------------------------------------------------------ soak
def soak(duration=600.0, strategy='idc', composed=False, sample=SOAK_SAMPLE_S, record=False,
         workdir=None, executor='stock', keep=False, stop_on_fault=True, tolerant=False,
         log=print, rt_priority=0):
    """
    Run the loop for ``duration`` s: RSS of each node every ``sample`` s, rate per minute.

    Rates come from the nodes' diagnostics (cumulative counters, differenced
    per minute): plant steps/s and ticks/s (timer callbacks that published a
    state), controller cycles/s, answers in time per step, late cycles. The
    verdict: memory grows when a node's RSS over the last half exceeds the
    first half's by more than 5 MiB and 5 %; the rate decays when the last
    minute's controller rate is more than 2 % below the first full minute's.
    When the plant stops (the loop went unstable and left the workspace) the
    soak ends there (``stop_on_fault``) and says when (``loop_stopped``).
    """
    domain = claim_domain(ids=DOMAINS)
    workdir = Path(workdir or tempfile.mkdtemp(prefix='redpar_soak_'))
    obs = Observer(domain, topics={})
    samples, minutes = [], []
    try:
        extra = TOLERANT if tolerant else None
        with LoopRun(strategy, composed, domain, workdir, record, executor, extra,
                     rt_priority=rt_priority) as run:
            _wait_running(obs, run, ['trajectory_publisher']
                          + (['recorder'] if record else []))
            time.sleep(2.0)
            pids = run.pids()
            log(f"soak: {duration:g} s, {strategy}, {'composed' if composed else 'separate'}"
                f"{', recorder on' if record else ''}; pids {pids}")
            start = time.monotonic()
            next_sample, next_minute, last, stopped = start, start, None, None
            while True:
                now = time.monotonic()
                if now >= next_sample:
                    samples.append((now - start, {n: rss_mb(p) for n, p in pids.items()},
                                    _cpu(pids)))
                    next_sample += sample
                if now >= next_minute:
                    counters = _counters(obs)
                    if counters:
                        counters.update(cpu=_cpu(pids), busy=machine_busy())
                    if last is not None and counters:
                        minutes.append(_minute(last, counters, now - start))
                        log('  ' + _minute_row(minutes[-1], samples[-1][1]))
                    last = counters
                    next_minute += 60.0
                plant = obs.diagnostics('plant_simulator')
                if plant and 'plant stopped' in plant[2] and stopped is None:
                    stopped = (round(now - start, 1), plant[2])
                    log(f'  the loop stopped at t = {stopped[0]} s: {plant[2]}')
                    if stop_on_fault:
                        break
                if now - start >= duration:
                    break
                if not run.alive():
                    raise RuntimeError('a node exited during the soak (log %s)' % run.log.name)
                time.sleep(min(next_sample, next_minute, start + duration) - now + 1e-3)
            code = run.stop()
            if record and not keep:
                Path(run.record).unlink(missing_ok=True)
    finally:
        obs.close()
        release_domain(domain)
    out = {'duration_s': duration, 'strategy': strategy,
           'layout': 'composed' if composed else 'separate', 'record': record,
           'exit_code': code, 'machine': machine_facts(),
           'rss_mb': {n: [s[1][n] for s in samples] for n in pids},
           'sample_s': sample, 'minutes': minutes, 'executor': executor,
           'params': extra, 'rt_priority': rt_priority,
           'loop_stopped': None if stopped is None else {'at_s': stopped[0],
                                                         'message': stopped[1]}}
    out['verdict'] = _verdict(out)
    log(soak_table(out))
    return out


def _counters(obs):
    plant, ctrl = obs.diagnostics('plant_simulator'), obs.diagnostics('controller')
    if not plant or not ctrl:
        return None
    p, c = plant[3], ctrl[3]
    return {'t': time.monotonic(), 'steps': int(p.get('steps', 0)),
            'in_time': int(p.get('answers in time', 0)),
            'timeouts': int(p.get('command timeouts', 0)),
            'skipped': int(p.get('skipped periods', 0)),
            'plant_late': int(p.get('late cycles', 0)), 'cycles': int(c.get('cycles', 0)),
            'ctrl_late': int(c.get('late cycles', 0)),
            'tick_hz': float(p.get('rate achieved [Hz]', 0.0)),
            'fault': plant[2] if 'plant stopped' in plant[2] else ''}


def _minute(a, b, at):
    span = b['t'] - a['t']
    steps = max(b['steps'] - a['steps'], 1)
    cpu = {n: round(100.0 * (b['cpu'][n] - a['cpu'][n]) / span, 1) for n in b['cpu']
           if a['cpu'].get(n) is not None and b['cpu'].get(n) is not None}
    busy = 100.0 * (b['busy'][0] - a['busy'][0]) / span
    return {'at_s': round(at, 1), 'plant_steps_hz': (b['steps'] - a['steps']) / span,
            'cpu_percent': cpu, 'others_cpu_percent': round(busy - sum(cpu.values()), 1),
            'plant_fault': b.get('fault', ''),
            'controller_hz': (b['cycles'] - a['cycles']) / span,
            'answers_in_time': (b['in_time'] - a['in_time']) / steps,
            'plant_late': b['plant_late'] - a['plant_late'],
            'controller_late': b['ctrl_late'] - a['ctrl_late'],
            'command_timeouts': b['timeouts'] - a['timeouts'],
            'skipped': b['skipped'] - a['skipped'], 'tick_hz_last_window': b['tick_hz'],
            'load_1min': round(os.getloadavg()[0], 2)}


def _minute_row(m, rss):
    mem = ' '.join(f'{n[:5]}={v:.1f}' for n, v in rss.items() if v is not None)
    cpu = ' '.join(f'{n[:5]}={v:.0f}' for n, v in m['cpu_percent'].items())
    return (f"t={m['at_s']:6.0f} s  plant {m['plant_steps_hz']:7.1f} steps/s  controller "
            f"{m['controller_hz']:7.1f} Hz  in time {100 * m['answers_in_time']:5.1f} %  late "
            f"{m['plant_late']}/{m['controller_late']}  timeouts {m['command_timeouts']}  "
            f"cpu % {cpu} others {m['others_cpu_percent']:.0f}  RSS MiB {mem}"
            + (f"  PLANT STOPPED: {m['plant_fault'][:80]}" if m['plant_fault'] else ''))


def _verdict(out):
    grows = {}
    for n, series in out['rss_mb'].items():
        s = [v for v in series if v is not None]
        if len(s) < 4:
            continue
        h = len(s) // 2
        first, second = float(np.mean(s[:h])), float(np.mean(s[h:]))
        grows[n] = {'first_half_mb': round(first, 1), 'second_half_mb': round(second, 1),
                    'start_mb': round(s[0], 1), 'end_mb': round(s[-1], 1),
                    'grows': bool(second - first > 5.0 and second > 1.05 * first)}
    m = out['minutes']
    decays = None
    if len(m) >= 2:
        decays = bool(m[-1]['controller_hz'] < 0.98 * m[0]['controller_hz'])
    return {'memory': grows, 'memory_grows': any(g['grows'] for g in grows.values()),
            'rate_decays': decays}


def soak_table(out):
    lines = [f"soak {out['duration_s']:g} s ({out['layout']}, {out['strategy']}): RSS every "
             f"{out['sample_s']:g} s [MiB]"]
    names = list(out['rss_mb'])
    lines.append('  t [s] ' + ''.join(f'{n[:20]:>22}' for n in names))
    for i in range(len(next(iter(out['rss_mb'].values()), []))):
        vals = ''.join(f"{(out['rss_mb'][n][i] or float('nan')):>22.1f}" for n in names)
        lines.append(f"  {i * out['sample_s']:5.0f} {vals}")
    lines.append('  per minute: t [s], plant steps/s, controller Hz, answers in time %, '
                 "late (plant/controller), command timeouts, others' CPU %")
    for m in out['minutes']:
        lines.append(f"  {m['at_s']:6.0f} {m['plant_steps_hz']:8.1f} {m['controller_hz']:8.1f} "
                     f"{100 * m['answers_in_time']:6.1f} {m['plant_late']:>6}/"
                     f"{m['controller_late']:<6} {m['command_timeouts']:>5} "
                     f"{m['others_cpu_percent']:6.0f}"
                     + ('  plant stopped' if m['plant_fault'] else ''))
    v = out['verdict']
    if out.get('loop_stopped'):
        lines.append(f"  THE LOOP STOPPED at t = {out['loop_stopped']['at_s']} s: "
                     f"{out['loop_stopped']['message'][:160]}")
    lines.append(f"  memory grows: {v['memory_grows']} "
                 + ', '.join(f"{n} {g['start_mb']}->{g['end_mb']} MiB" for n, g in
                             v['memory'].items())
                 + f"; rate decays: {v['rate_decays']}")
    return '\n'.join(lines)


# ------------------------------------------------------------------------ command
PROG = 'python -m redpar_ros.nodes.bench_loop'


def build_parser():
    p = argparse.ArgumentParser(prog=PROG,
                                description=__doc__.strip().split('\n')[0])
    p.add_argument('--strategies', nargs='+', default=list(STRATEGIES), choices=STRATEGIES)
    p.add_argument('--layouts', nargs='+', default=list(LAYOUTS), choices=LAYOUTS)
    p.add_argument('--duration', type=float, default=20.0, metavar='S',
                   help='measured seconds per run (default 20)')
    p.add_argument('--warmup', type=float, default=2.0, metavar='S',
                   help='seconds of running loop before the window (default 2)')
    p.add_argument('--executor', choices=EXECUTORS, default=['stock'], nargs='+',
                   help="stock: redpar-bringup (default); single/events: this module's "
                        "runner on rclpy's SingleThreadedExecutor / EventsExecutor; results "
                        'of a non-stock executor go to ros_loop_<executor>')
    p.add_argument('--floor', type=float, default=None, metavar='S',
                   help="instead: the machine's timer floor only (a bare 1 kHz sleep loop for "
                        'S s at --rt-priority, then one with 0.5 ms of fixed work per period) '
                        '-> ros_floor[_rt], ros_floor[_rt]_work')
    p.add_argument('--costs', action='store_true',
                   help="instead: the costs of one cycle's pieces (conversion, work, "
                        'allocation, executor) -> ros_costs')
    p.add_argument('--soak', type=float, default=None, metavar='S',
                   help='instead: run the loop S s (>= 600 for the soak), RSS every 10 s')
    p.add_argument('--composed', action='store_true', help='soak: the composed layout')
    p.add_argument('--strategy', default='idc', choices=STRATEGIES,
                   help='soak (and --run-nodes): the law')
    p.add_argument('--record', action='store_true', help='soak: with the recorder')
    p.add_argument('--tolerant', action='store_true',
                   help='soak: command_timeout and feedback_timeout 0.1 s (default 0.01 s), '
                        'as the tests give a loaded machine')
    p.add_argument('--quiet', type=float, default=None, metavar='PCT',
                   help='before each run, wait (up to --max-wait s) until the machine is '
                        "below PCT %% busy (of all cores): other people's jobs")
    p.add_argument('--max-wait', type=float, default=600.0, metavar='S')
    p.add_argument('--no-record', action='store_true',
                   help='bench: without the recorder (results go to ros_loop..._norecord)')
    p.add_argument('--keep', action='store_true', help='keep the recordings')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='bench and soak: redpar-bringup --rt-priority N (SCHED_FIFO for the '
                        'plant and the controller; bench results go to ros_loop..._rt)')
    p.add_argument('--workdir', type=Path, default=None)
    p.add_argument('--out', type=Path, default=Path('bench-results.json'),
                   help='results merged into this file (default ./bench-results.json)')
    internal = p.add_argument_group('runner (started by the bench itself)')
    internal.add_argument('--run-nodes', nargs='+', choices=LOOP_NODES, default=None,
                          metavar='NODE', help='run these nodes in this process and exit')
    internal.add_argument('--params-file', action='append', default=[], metavar='FILE')
    internal.add_argument('--stats', type=Path, default=None, metavar='FILE')
    return p


def _terminate(signum, _frame):
    raise SystemExit(128 + signum)  # unwinds: the runs' children are stopped on the way


def check_options(args):
    """Return the error text of the first invalid option of ``args`` (None if all are valid)."""
    def seconds(name, value, zero=False):
        if value is None or (math.isfinite(value) and (value >= 0 if zero else value > 0)):
            return None
        return f"{name} must be a number of seconds {'>=' if zero else '>'} 0, got {value}"

    for error in (seconds('--duration', args.duration), seconds('--warmup', args.warmup, True),
                  seconds('--floor', args.floor), seconds('--soak', args.soak),
                  seconds('--max-wait', args.max_wait, True)):
        if error:
            return error
    if args.quiet is not None and not (math.isfinite(args.quiet) and 0 < args.quiet <= 100):
        return f'--quiet must be a percentage in (0, 100], got {args.quiet}'
    if args.rt_priority != 0 and not 2 <= args.rt_priority <= 99:
        return ('--rt-priority must be 0 (normal scheduling) or a SCHED_FIFO priority '
                f'2-99, got {args.rt_priority}')
    return None


def main(argv=None):
    """Entry point: the bench (default), ``--soak S``, or the runner ``--run-nodes``."""
    args = build_parser().parse_args(argv)
    if args.run_nodes:
        ex = args.executor[0]
        return run_nodes(args.run_nodes, ex if ex != 'stock' else 'single',
                         args.strategy, args.params_file, args.stats)
    from redpar_ros.bench import ResultsError, startup_error
    error = startup_error(args, check_options)
    if error is not None:
        print(f'{PROG}: error: {error}', file=sys.stderr)
        return 2
    try:
        return _main(args)
    except ResultsError as exc:  # the results file changed meanwhile
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 2


def _main(args):
    from redpar_ros.bench import write_results
    signal.signal(signal.SIGTERM, _terminate)
    if args.floor is not None:
        f = timer_floor(args.floor, args.rt_priority)
        print(floor_text(f))
        w = timer_floor(args.floor, args.rt_priority, work=FLOOR_WORK_S)
        print(floor_text(w))
        key = 'ros_floor' + ('_rt' if args.rt_priority else '')
        write_results(args.out, {key: f, key + '_work': w})
        return 0
    if args.costs:
        write_results(args.out, {'ros_costs': costs()})
        print(f'results merged into {args.out.resolve()} (ros_costs)')
        return 0
    if args.soak is not None:
        out = soak(args.soak, args.strategy, args.composed, record=args.record,
                   workdir=args.workdir, executor=args.executor[0], keep=args.keep,
                   tolerant=args.tolerant, rt_priority=args.rt_priority)
        write_results(args.out, {'ros_soak': out})
        print(f'results merged into {args.out.resolve()} (ros_soak)')
        return 0
    res = bench(args.strategies, args.layouts, args.duration, args.warmup, args.workdir,
                keep=args.keep, executor=args.executor, record=not args.no_record,
                quiet=args.quiet, max_wait=args.max_wait, rt_priority=args.rt_priority)
    keys = []
    for ex, per in res.items():
        key = ('ros_loop' if ex == 'stock' else f'ros_loop_{ex}') + (
            '_norecord' if args.no_record else '') + ('_rt' if args.rt_priority else '')
        write_results(args.out, {key: {**per, 'machine': machine_facts(), 'targets': TARGETS}})
        keys.append(key)
    print(f"results merged into {args.out.resolve()} ({', '.join(keys)})")
    return 0


if __name__ == '__main__':
    sys.exit(main())
