"""
Beyond one machine: the plant and the controller in separate network namespaces.

Two namespaces joined by a veth pair on a private /30 (10.213.7.1 and
10.213.7.2, the project's own test hosts inside this sandbox): the plant, the
trajectory publisher and the recorder in one, the controller in the other.
DDS must cross the veth: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` with the
other side in ``ROS_STATIC_PEERS``, and Fast DDS limited to UDPv4
(``FASTDDS_BUILTIN_TRANSPORTS``) so that no shared-memory shortcut between the
two sides (they share /dev/shm) carries the loop. The loop runs in lockstep
over a short trajectory and must equal ``sim.run`` (as on one machine), and
the veth's counters must show the traffic.

Needs root and ``ip`` (iproute2) with network namespaces; skips otherwise.
The namespaces are always deleted (fixture finalizer), also those a killed
earlier run left behind.
"""

import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from redpar_ros import recording as R
from redpar_ros.domains import DIE_WITH_PARENT_CODE
from redpar_ros.sim import run, SimConfig
from redpar_ros.trajectory import Trajectory
from test_nodes_harness import (
    claim_domain,
    EQUAL,
    PARAMS_FILES,
    release_domain,
    SHORT_TRAJECTORY,
    wait_for,
)

SIDE_A, SIDE_B = '10.213.7.1', '10.213.7.2'  # plant side, controller side
PREFIX = 'redpar_tst'


def _ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=30,
                          check=check)


def _stale_namespaces():
    """Namespaces of this test whose creating process is gone."""
    out = _ip('netns', 'list', check=False).stdout.split()
    names = [n for n in out if n.startswith(PREFIX + '_')]
    stale = []
    for name in names:
        try:
            pid = int(name.rsplit('_', 1)[1])
        except ValueError:
            continue
        if not Path(f'/proc/{pid}').exists():
            stale.append(name)
    return stale


class Namespaces:
    """Two network namespaces joined by a veth pair, each with lo up."""

    def __init__(self):
        pid = os.getpid()
        self.a, self.b = f'{PREFIX}_a_{pid}', f'{PREFIX}_b_{pid}'
        self.veth_a, self.veth_b = f'rpa{pid % 10**7}', f'rpb{pid % 10**7}'
        self.procs = []
        for name in _stale_namespaces():
            _ip('netns', 'del', name, check=False)
        for ns in (self.a, self.b):
            _ip('netns', 'add', ns)
        _ip('link', 'add', self.veth_a, 'type', 'veth', 'peer', 'name', self.veth_b)
        for ns, dev, addr in ((self.a, self.veth_a, SIDE_A), (self.b, self.veth_b, SIDE_B)):
            _ip('link', 'set', dev, 'netns', ns)
            self.run(ns, 'ip', 'addr', 'add', f'{addr}/30', 'dev', dev)
            self.run(ns, 'ip', 'link', 'set', dev, 'up')
            self.run(ns, 'ip', 'link', 'set', 'lo', 'up')
            # DDS discovery multicast goes out of the veth
            self.run(ns, 'ip', 'route', 'add', '224.0.0.0/4', 'dev', dev)

    def run(self, ns, *cmd):
        return subprocess.run(['ip', 'netns', 'exec', ns, *cmd], capture_output=True,
                              text=True, timeout=30, check=True)

    def bytes_received(self, ns, dev):
        return int(self.run(ns, 'cat', f'/sys/class/net/{dev}/statistics/rx_bytes').stdout)

    def start(self, ns, env, module, args, log):
        """``python -m redpar_ros.nodes.<module>`` in ``ns`` with ``env``; dies with us."""
        cmd = ['ip', 'netns', 'exec', ns, 'env', *[f'{k}={v}' for k, v in env.items()],
               sys.executable, '-c', DIE_WITH_PARENT_CODE, '-m', f'redpar_ros.nodes.{module}',
               *args]
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def close(self):
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except OSError:
                    pass
                proc.wait()
        for ns in (self.a, self.b):
            _ip('netns', 'del', ns, check=False)


@pytest.fixture
def namespaces():
    if shutil.which('ip') is None:
        pytest.skip('no `ip` command (iproute2)')
    if os.geteuid() != 0:
        pytest.skip('network namespaces need root')
    probe = f'{PREFIX}_probe_{os.getpid()}'
    made = subprocess.run(['ip', 'netns', 'add', probe], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f'cannot create a network namespace: {made.stderr.strip()}')
    subprocess.run(['ip', 'netns', 'del', probe], capture_output=True)
    try:
        ns = Namespaces()
    except subprocess.CalledProcessError as exc:
        for name in (f'{PREFIX}_a_{os.getpid()}', f'{PREFIX}_b_{os.getpid()}'):
            subprocess.run(['ip', 'netns', 'del', name], capture_output=True)
        pytest.skip(f"cannot set up the namespaces: {' '.join(exc.cmd)}: {exc.stderr.strip()}")
    try:
        yield ns
    finally:
        ns.close()


def side_env(domain, peer):
    """Return the environment of the nodes of one side: DDS over the veth, to ``peer``."""
    env = {'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
           'ROS_STATIC_PEERS': peer, 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4',
           'AMENT_PREFIX_PATH': str(Path(sys.prefix)), 'PYTHONUNBUFFERED': '1',
           'PATH': os.environ.get('PATH', '/usr/bin:/bin'), 'HOME': os.environ.get('HOME', '/')}
    for key in ('OPENBLAS_NUM_THREADS', 'PYTHONHASHSEED'):
        if key in os.environ:
            env[key] = os.environ[key]
    return env


def node_args(name, *params):
    out = ['--ros-args', '--params-file', str(PARAMS_FILES[name])]
    for p in params:
        out += ['-p', p]
    return out


@pytest.mark.realtime
def test_loop_closes_across_network_namespaces(namespaces, tmp_path):
    ns = namespaces
    traj_file = tmp_path / 'short.yaml'
    traj_file.write_text(SHORT_TRAJECTORY)
    traj = Trajectory.from_yaml(traj_file, dt=0.001)
    steps = traj.n_samples - 1
    out = tmp_path / 'netns.mcap'
    logs = {n: open(tmp_path / f'{n}.log', 'w') for n in
            ('recorder', 'plant_simulator', 'controller', 'trajectory_publisher')}
    domain = claim_domain(90, ids=range(90, 100))
    try:
        env_a, env_b = side_env(domain, SIDE_B), side_env(domain, SIDE_A)
        rx0 = ns.bytes_received(ns.a, ns.veth_a), ns.bytes_received(ns.b, ns.veth_b)
        sim = ['-p', 'use_sim_time:=true']
        t_start = time.monotonic()
        recorder = ns.start(ns.a, env_a, 'recorder', ['--ros-args', '-p', f'output:={out}',
                                                      *sim], logs['recorder'])
        text = lambda name: (tmp_path / f'{name}.log').read_text()  # noqa: E731
        assert wait_for(lambda: 'recording' in text('recorder'), 60), text('recorder')
        # The controller first (idle without feedback), matched across the veth by the
        # recorder; then the trajectory publisher (idle until the plant's /clock),
        # matched by the recorder; then the plant, which waits for the controller's and
        # the recorder's subscriptions (wait_for_subscribers) and re-sends its first
        # state (and /clock) until answered: the loop starts with the first reference,
        # and the recorder has every topic from step 0 (a lockstep step takes 3-10 ms
        # across the veth: the whole run may be shorter than a late discovery).
        ns.start(ns.b, env_b, 'controller', node_args('controller', 'strategy:=idc',
                                                      'use_sim_time:=true'),
                 logs['controller'])
        assert wait_for(lambda: '/redpar/command: 1 publisher(s) matched' in text('recorder'),
                        60), 'no discovery across the veth:\n' + text('recorder')
        ns.start(ns.a, env_a, 'trajectory_publisher', node_args(
            'trajectory_publisher', 'use_sim_time:=true', 'start_delay:=0.0',
            f'trajectory_file:={traj_file}'), logs['trajectory_publisher'])
        assert wait_for(lambda: '/redpar/reference: 1 publisher(s) matched'
                        in text('recorder'), 60), text('recorder')
        t_loop = time.monotonic()
        plant = ns.start(ns.a, env_a, 'plant_simulator', node_args(
            'plant_simulator', 'mode:=lockstep', 'use_sim_time:=true',
            f'duration:={steps / 1000}', f'trajectory_file:={traj_file}',
            'wait_for_subscribers:=2'), logs['plant_simulator'])
        assert plant.wait(180) == 0, text('plant_simulator')
        wall = time.monotonic() - t_loop
        for proc in ns.procs[1:]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        hung = []
        for proc in ns.procs[1:]:
            module = proc.args[proc.args.index('-m') + 1]
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:  # seen once in ~10 runs (the controller, in
                hung.append(module)  # its namespace); not this test's subject: reported
                proc.kill()  # below, the loop is what is asserted
                proc.wait()
            if proc.returncode == 1 and 'Timeout (0:00:' in text(module.rsplit('.', 1)[-1]):
                hung.append(f'{module}, ended by bounded_teardown')  # the same, bounded
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(30) == 0, text('recorder')
        rx1 = ns.bytes_received(ns.a, ns.veth_a), ns.bytes_received(ns.b, ns.veth_b)
    finally:
        release_domain(domain)
        for f in logs.values():
            f.close()
    rec = R.read_run(out)
    offline = run(SimConfig(strategy='idc'), trajectory=traj)
    k = rec.t_state_ns // 1_000_000
    # every recorded state on the 1 ms grid; the plant lingers 0.25 s after its
    # last step so that its last (best-effort, sent once) state leaves the
    # process, but a datagram may still be lost: the last one or two may be missing
    assert np.array_equal(rec.t_state_ns, k * 1_000_000) and k[-1] >= steps - 2
    err = float(np.abs(rec.pose - offline.pose[k]).max())
    crossed = (rx1[0] - rx0[0], rx1[1] - rx0[1])
    if hung:
        print(f'\nWARNING: hung in its exit after SIGINT: {hung} '
              '(docs/realtime.md, Notes: a rare exit hang across namespaces)')
    print(f"\n{steps} lockstep steps across the veth in {wall:.1f} s with the plant's start "
          f'({1e3 * wall / steps:.2f} ms per step, set-up {t_loop - t_start:.1f} s); '
          f"{len(k)} states and {len(rec.t_cmd)} commands recorded on the plant's side; "
          f'max |ROS - sim.run| = {err:.3g} m; veth received {crossed[0] / 1e3:.0f} kB on the '
          f"plant's side, {crossed[1] / 1e3:.0f} kB on the controller's")
    assert len(k) >= 0.9 * (steps + 1) and len(rec.t_cmd) >= 0.9 * steps
    assert err <= EQUAL
    # every state went to the controller and every command came back over the veth
    assert crossed[0] > 100 * steps and crossed[1] > 100 * steps
    for name in ('recorder', 'plant_simulator', 'controller', 'trajectory_publisher'):
        assert 'Traceback' not in (tmp_path / f'{name}.log').read_text()
