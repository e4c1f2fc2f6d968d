"""
Helpers of the node tests: isolated child processes and an in-process probe node.

Every test that starts nodes gets its own ``ROS_DOMAIN_ID`` (locked against
other test processes, :func:`claim_domain`) and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; the fixture kills every child it
started, whatever happens. (This module holds no tests.)
"""

import contextlib
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from redpar_ros.domains import claim_domain as _claim_domain
from redpar_ros.domains import DIE_WITH_PARENT, release_domain  # noqa: F401 (re-exported)

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
PARAMS_FILES = {'trajectory_publisher': CONFIG / 'trajectory_publisher.yaml',
                'controller': CONFIG / 'controller.yaml',
                'plant_simulator': CONFIG / 'plant_simulator.yaml'}
#: A short path (0.64 s: a line and an arc, psi oscillating) for the node tests
#: that run the whole loop.
SHORT_TRAJECTORY = """
start: {position: [0.07, 0.042], heading_deg: 180.0}
speed: 0.2
ramp_time: 0.25
sampling_period: 0.001
psi: {type: sine, amplitude: 0.02, cycles: 1.0, offset: 0.0}
segments:
  - {type: line, length: 0.03}
  - {type: arc, radius: 0.03, angle_deg: 90.0}
"""
EQUAL = 1e-9  # [m]: a lockstep ROS run equals redpar-sim to this (the brief's bound)


def ros_env(domain):
    """Environment of an isolated ROS graph on ``domain``."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=str(Path(sys.prefix)), PYTHONUNBUFFERED='1')
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


class Processes:
    """Nodes started as child processes (``python -m redpar_ros.nodes.<name>``)."""

    def __init__(self, domain, logdir):
        self.domain, self.logdir, self.env = domain, Path(logdir), ros_env(domain)
        self.procs = {}

    def start(self, name, *params, module=None, args=()):
        """Start node ``name`` with its params file and ``-p`` overrides ``params``."""
        cmd = [sys.executable, '-m', f'redpar_ros.nodes.{module or name}', *args]
        if name in PARAMS_FILES:
            cmd += ['--ros-args', '--params-file', str(PARAMS_FILES[name])]
            for p in params:
                cmd += ['-p', p]
        out = open(self.logdir / f'{name}.out', 'w')
        err = open(self.logdir / f'{name}.err', 'w')
        self.procs[name] = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=err,
                                            start_new_session=True)
        return self.procs[name]

    def stderr(self, name):
        return (self.logdir / f'{name}.err').read_text()

    def stop(self, name, sig=signal.SIGINT, timeout=10.0):
        """Signal one node and return its exit code (SIGKILL after ``timeout``)."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def stop_clean(self, name, sig=signal.SIGINT, after_peer_kill=False):
        """
        Stop ``name`` with ``sig`` and assert that it exited cleanly (code 0).

        ``after_peer_kill``: another node of this graph was killed with SIGKILL
        during the test. Fast DDS 2.14 then sometimes fails the stopping node
        in its last step, the DDS participant's teardown under ``destroy_node``,
        in one of two ways (docs/realtime.md, Faults):

        - a crash (about 1 stop in 30-50 here): a peer killed while it held a
          lock of this node's shared-memory port leaves the port broken; the
          port's listener thread re-creates it when the teardown wakes it, and
          frees the old one while the teardown still locks its mutex
          (``SharedMemChannelResource::release`` -> ``interprocess_mutex::lock``
          on the unmapped segment, from a core dump);
        - a livelock (``DomainParticipant::set_listener`` spinning, from gdb),
          which the node's :func:`~redpar_ros.nodes.common.bounded_teardown`
          ends after 5 s with exit code 1 and a dump of the stacks.

        Only those, recognised by :func:`fastdds_teardown_failure`, are accepted
        then, and they are printed; any other non-zero code fails.
        """
        code = self.stop(name, sig)
        if code != 0 and after_peer_kill and fastdds_teardown_failure(code, self.stderr(name)):
            print(f"\n{name}: exit code {code} in the DDS participant's teardown after a "
                  f"peer's SIGKILL (Fast DDS shared-memory transport; docs/realtime.md, "
                  f'Faults): accepted')
            return code
        assert code == 0, f'{name} exited with {code}:\n{self.stderr(name)[-3000:]}'
        return code

    def stop_all(self):
        for name in list(self.procs):
            self.stop(name, timeout=5.0)


#: The first line of the fault handler's dump when bounded_teardown ends a node.
_TEARDOWN_TIMEOUT = re.compile(r'^Timeout \(\d+:\d\d:\d\d(\.\d+)?\)!$', re.M)
_THREAD = re.compile(r'^Thread 0x[0-9a-f]+ \(most recent call first\):$', re.M)


def fastdds_teardown_failure(code, stderr):
    """
    Return True when a node's exit is one of the Fast DDS teardown failures.

    True when a node's exit (``code``, its ``stderr``) is one of the Fast DDS teardown
    failures of :meth:`Processes.stop_clean`, in rclpy's ``destroy_node`` called from
    the node's own shutdown (``redpar_ros/nodes/...``), i.e. after everything of the
    node's own had ended:

    - the crash: SIGSEGV, and Python's fault handler shows the crashing thread there;
    - the livelock: exit code 1 from :func:`~redpar_ros.nodes.common.bounded_teardown`,
      whose dump shows a thread there.
    """
    if code == -signal.SIGSEGV and 'Fatal Python error: Segmentation fault' in stderr:
        blocks = [stderr.split('Current thread', 1)[-1]]
    elif code == 1 and (timeout := _TEARDOWN_TIMEOUT.search(stderr)):
        blocks = _THREAD.split(stderr[timeout.end():])[1:]
    else:
        return False
    for block in blocks:
        frames = block.splitlines()[1:3]
        if (len(frames) == 2 and 'rclpy/node.py' in frames[0] and 'in destroy_node' in frames[0]
                and 'redpar_ros/nodes/' in frames[1]):
            return True
    return False


@contextlib.contextmanager
def rclpy_context(domain):
    """
    Yield an rclpy context of this process on ``domain``; shut it down after.

    The context has localhost discovery (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``).
    """
    import rclpy
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def claim_domain(preferred, ids=range(50, 80)):
    """
    Claim a ROS_DOMAIN_ID no other test process holds, ``preferred`` first.

    The domain is held until released (:func:`redpar_ros.domains.claim_domain`; node
    tests use 50-79).
    """
    return _claim_domain(preferred, ids)


@pytest.fixture
def ros(tmp_path):
    """
    Yield a factory that starts a test's processes and probe on a ROS domain.

    Factory ``ros(domain) -> (Processes, Probe)`` on ``domain`` (or a free one if another
    test process holds it); all children killed and the domain released at teardown.
    """
    made, domains = [], []

    def make(domain):
        domain = claim_domain(domain)
        domains.append(domain)
        logdir = tmp_path / f'domain{domain}'
        logdir.mkdir()
        procs = Processes(domain, logdir)
        made.append(procs)
        probe = Probe(domain)
        made.append(probe)
        return procs, probe
    try:
        yield make
    finally:
        for item in reversed(made):
            item.stop_all() if isinstance(item, Processes) else item.close()
        for domain in domains:
            release_domain(domain)


class Probe:
    """An rclpy node in the test process, spun in a thread, on its own context."""

    def __init__(self, domain):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.deferred = []
        self._parameter_clients = {}
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        while not self._stop and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                break

    def record(self, msg_type, topic, qos=None, raw=False, deferred=False):
        """
        Collect every message of ``topic`` into a list of (monotonic time, msg).

        ``raw``: keep the serialized bytes; :func:`decoded` decodes.
        ``deferred``: the messages wait in a deep DDS history of a node that is
        not spun, so that recording a 1 kHz stream costs the test process
        (nearly) nothing while the nodes run; :meth:`collect` takes them.
        """
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        box = []
        depth = 20000 if deferred else 1000
        qos = qos or QoSProfile(depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT)

        def cb(msg):
            with self.lock:
                box.append((time.monotonic(), msg))
        node = self.node
        if deferred:
            import rclpy
            node = rclpy.create_node(f'probe_deferred_{len(self.deferred)}',
                                     context=self.context, start_parameter_services=False)
            self.deferred.append((node, box))
        node.create_subscription(msg_type, topic, cb, qos, raw=raw)
        return box

    def collect(self, timeout=10.0):
        """Take what the deferred recordings hold (until nothing comes for 0.2 s)."""
        from rclpy.executors import SingleThreadedExecutor
        for node, box in self.deferred:
            executor = SingleThreadedExecutor(context=self.context)
            executor.add_node(node)
            end, last, n = time.monotonic() + timeout, time.monotonic(), -1
            while time.monotonic() < end and time.monotonic() - last < 0.2:
                executor.spin_once(timeout_sec=0.05)
                if len(box) != n:
                    n, last = len(box), time.monotonic()
            executor.shutdown(0.5)

    def publisher(self, msg_type, topic):
        """Create a publisher with the nodes' loop QoS (best effort, keep last 1)."""
        from redpar_ros.nodes.common import LOOP_QOS
        return self.node.create_publisher(msg_type, topic, LOOP_QOS)

    def parameter_client(self, node_name, timeout=10.0):
        """
        Return the probe's parameter client of ``node_name``, made on the first call.

        It is made (and its services matched) on the first call, then kept: a new
        client's six service clients take hundreds of ms to be matched on a loaded
        machine, which a request made at a chosen moment of a running loop cannot wait
        for.
        """
        from rclpy.parameter_client import AsyncParameterClient
        client = self._parameter_clients.get(node_name)
        if client is None:
            client = AsyncParameterClient(self.node, node_name)
            self._parameter_clients[node_name] = client
        assert client.wait_for_services(timeout_sec=timeout), f'{node_name}: no services'
        return client

    def set_parameters(self, node_name, values, timeout=10.0):
        """
        Set parameters ``values`` (dict) of ``node_name`` with the set_parameters service.

        Returns the list of SetParametersResult (successful, reason).
        """
        from rclpy.parameter import Parameter
        client = self.parameter_client(node_name, timeout)
        future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        assert wait_for(future.done, timeout), f'{node_name}: set_parameters timed out'
        return future.result().results

    def get_parameters(self, node_name, names, timeout=10.0):
        from rclpy.parameter import parameter_value_to_python
        client = self.parameter_client(node_name, timeout)
        future = client.get_parameters(list(names))
        assert wait_for(future.done, timeout)
        return [parameter_value_to_python(v) for v in future.result().values]

    def close(self):
        self._stop = True
        self.thread.join(2.0)
        self.executor.shutdown(0.5)
        for node, _ in self.deferred:
            node.destroy_node()
        self.node.destroy_node()
        self.context.try_shutdown()


def wait_for(predicate, timeout, period=0.05):
    """Poll ``predicate`` until true or ``timeout`` s; returns its last value."""
    end = time.monotonic() + timeout
    value = predicate()
    while not value and time.monotonic() < end:
        time.sleep(period)
        value = predicate()
    return value


def decoded(box, msg_type):
    """Messages of a box recorded with ``raw=True``, deserialized."""
    from rclpy.serialization import deserialize_message
    return [(t, deserialize_message(m, msg_type) if isinstance(m, bytes) else m)
            for t, m in list(box)]


#: [s] a gap between the plant's states this long after a kill is the stall of
#: :func:`torque_after_kill`, reported by the tests.
SHM_STALL = 0.5


def efforts(box):
    """
    Return (stamp [ns], max |effort| [N m]) of the joint states in ``box``.

    ``box`` is recorded with ``raw=True``; the list is what :func:`torque_after_kill`
    reads.
    """
    from redpar_ros.nodes.common import stamp_ns
    from sensor_msgs.msg import JointState
    return [(stamp_ns(m.header.stamp), np.abs(m.effort).max())
            for _, m in decoded(box, JointState)]


def stall_note(stall):
    """Return what a test prints about the ``stall`` [s] of :func:`torque_after_kill` (or "")."""
    return (f'the plant published nothing for {stall * 1e3:.0f} ms after the kill: the killed '
            f'controller held a shared-memory lock (torque_after_kill)' if stall > SHM_STALL
            else '')


def torque_after_kill(efforts, killed):
    """
    How the plant answered a controller killed at ``killed`` [ns].

    ``efforts``: (stamp [ns], max |effort| [N m]) of the plant's joint states.
    Returns ``(applied, zero, stall)`` in s after the kill: the stamp of the last
    state that still carried a torque (0.0 if none did), of the first with zero
    torque (None if none), and the longest interval between consecutive states.
    Asserts that no state after the first zero carries a torque.

    The safety property is ``applied``: no torque for longer than the timeout
    on the plant's time line. The first zero alone would not say it, for the
    plant may publish nothing for a while: a controller killed while it held
    the lock of a shared-memory port it shares with the plant leaves that
    lock taken, and the plant's next write waits for Fast DDS's 1 s lock
    timeout (``SharedMemManager::Port::try_push`` -> ``interprocess_mutex::lock``,
    seen with py-spy; about 1 kill in 40 here). The plant is not stepped in
    that second; its next state is stamped 1 s later, with zero torque
    (docs/realtime.md, Faults).
    """
    after = sorted((s, e) for s, e in efforts if s > killed)
    applied = max([(s - killed) * 1e-9 for s, e in after if e != 0.0], default=0.0)
    zeros = [s for s, e in after if e == 0.0]
    zero = (zeros[0] - killed) * 1e-9 if zeros else None
    if zeros:
        torque = [(s - killed) * 1e-9 for s, e in after if s > zeros[0] and e != 0.0]
        assert not torque, f'torque again {torque[:5]} s after the kill, after zero torque'
    stamps = [killed] + [s for s, _ in after]
    stall = max(np.diff(stamps), default=0) * 1e-9
    return applied, zero, stall


def platform_states(box):
    """Sorted unique (stamp [ns], pose (3,), velocity (3,)) of recorded platform states."""
    from redpar_ros.nodes.common import stamp_ns
    from sensor_msgs.msg import JointState
    seen = {}
    for _, msg in decoded(box, JointState):
        stamp = stamp_ns(msg.header.stamp)
        order = [list(msg.name).index(n) for n in ('x_E', 'y_E', 'psi')]
        seen[stamp] = (np.array(msg.position)[order], np.array(msg.velocity)[order])
    stamps = np.array(sorted(seen), dtype=np.int64)
    pose = np.array([seen[s][0] for s in stamps]).reshape(-1, 3)
    vel = np.array([seen[s][1] for s in stamps]).reshape(-1, 3)
    return stamps, pose, vel


def recorder_counts(out):
    """
    Return (written, dropped, dropped per topic) from the recorder's last line in ``out``.

    That line reads ``PATH: N messages written, M dropped (TOPIC n, ...)``.
    """
    found = re.findall(r'(\d+) messages written, (\d+) dropped(?: \(([^)]*)\))?', out)
    assert found, out  # the recorder's last line
    written, dropped, detail = found[-1]
    by_topic = {t: int(n) for t, n in (x.rsplit(' ', 1) for x in detail.split(', ') if x)}
    assert sum(by_topic.values()) == int(dropped), out
    return int(written), int(dropped), by_topic


def diagnostics_values(box, node_name, before=None):
    """
    Key/values of the last /diagnostics status of ``node_name``, and its level/message.

    ``before`` [ns]: the last one in an array stamped before it.
    """
    from redpar_ros.nodes.common import stamp_ns
    for _, arr in reversed(list(box)):
        if before is not None and stamp_ns(arr.header.stamp) >= before:
            continue
        for st in arr.status:
            if st.name == f'redpar/{node_name}':
                return {kv.key: kv.value for kv in st.values}, st.level, st.message
    return None, None, None
