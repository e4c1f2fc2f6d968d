"""redpar-bringup: separate processes or one composed process, lockstep and real time.

Exit code 0, no traceback, signals forwarded (the nodes run in their own
sessions, so only bringup sees the terminal's Ctrl-C and passes it on).
"""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from sensor_msgs.msg import JointState

from redpar_ros.sim import SimConfig, run
from test_nodes_harness import claim_domain, platform_states, release_domain, ros_env
from test_nodes_harness import Probe, wait_for


@pytest.fixture
def domain():
    d = claim_domain(75)
    try:
        yield d
    finally:
        release_domain(d)


def bringup(domain, tmp_path, *args):
    err = open(tmp_path / "bringup.err", "w")
    return subprocess.Popen([sys.executable, "-m", "redpar_ros.nodes.bringup", *args],
                            env=ros_env(domain), stdout=err, stderr=subprocess.STDOUT)


def finish(proc, tmp_path, timeout=90.0):
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise
    text = (tmp_path / "bringup.err").read_text()
    assert "Traceback" not in text, text
    return code, text


@pytest.mark.parametrize("composed", [False, True], ids=["processes", "composed"])
def test_lockstep_run_ends_cleanly_and_equals_the_offline_loop(domain, tmp_path, composed):
    probe = Probe(domain)
    try:
        states = probe.record(JointState, "/redpar/platform_state", raw=True)
        proc = bringup(domain, tmp_path, "--mode", "lockstep", "--strategy", "smc",
                       "--duration", "1.0", *(["--composed"] if composed else []))
        code, text = finish(proc, tmp_path)
        time.sleep(0.3)
    finally:
        probe.close()
    assert code == 0, text
    stamps, pose, _ = platform_states(states)  # the probe may connect after the start
    assert len(stamps) > 10 and stamps[-1] >= 990_000_000  # the very last may be in flight
    k = stamps // 1_000_000
    assert np.abs(pose - run(SimConfig(strategy="smc")).pose[k]).max() <= 1e-9


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_realtime_run_stops_on_a_signal(domain, tmp_path, sig):
    probe = Probe(domain)
    try:
        states = probe.record(JointState, "/redpar/joint_states", raw=True)
        proc = bringup(domain, tmp_path, "--strategy", "idc")
        assert wait_for(lambda: len(states) > 100, 60), "the nodes did not run"
        proc.send_signal(sig)
        code, text = finish(proc, tmp_path, timeout=30)
    finally:
        probe.close()
    assert code == 0, text


def test_record_writes_a_recording(domain, tmp_path):
    pytest.importorskip("redpar_ros.nodes.recorder")
    out = tmp_path / "run.mcap"
    proc = bringup(domain, tmp_path, "--mode", "lockstep", "--duration", "0.2",
                   "--record", str(out))
    code, text = finish(proc, tmp_path)
    assert code == 0, text
    assert out.is_file() and out.stat().st_size > 1000


def test_trajectory_publisher_parameters(tmp_path):
    """preview and loop change while it runs; the range is enforced; start_delay read-only."""
    from trajectory_msgs.msg import JointTrajectory
    from test_nodes_harness import Processes, decoded
    d = claim_domain(76)
    procs, probe = Processes(d, tmp_path), Probe(d)
    try:
        refs = probe.record(JointTrajectory, "/redpar/reference", raw=True)
        procs.start("trajectory_publisher")
        assert wait_for(lambda: len(refs) > 10, 30)
        assert len(decoded(refs[-1:], JointTrajectory)[0][1].points) == 11
        result, = probe.set_parameters("trajectory_publisher", {"preview": 15})
        assert result.successful
        n = len(refs)
        assert wait_for(lambda: len(refs) > n + 10, 10)
        assert len(decoded(refs[-1:], JointTrajectory)[0][1].points) == 16
        for values, reason in (({"preview": -1}, "out of range"),
                               ({"start_delay": 0.0}, "read-only")):
            result, = probe.set_parameters("trajectory_publisher", values)
            assert not result.successful and reason in result.reason, result.reason
        assert procs.stop("trajectory_publisher") == 0
        assert "Traceback" not in procs.stderr("trajectory_publisher")
    finally:
        procs.stop_all()
        probe.close()
        release_domain(d)
