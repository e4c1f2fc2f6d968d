"""
Tests of the demo's check of its recordings (redpar_ros.demo.gaps).

On recordings of the offline loop: complete, and with messages lost as a recorder
that falls behind loses them.
"""

import subprocess
import sys

from redpar_ros.demo import demo_domain, DEMO_DOMAINS, gaps
from redpar_ros.domains import release_domain
from redpar_ros.sim import run, SimConfig
from redpar_ros.simrecord import SimRecorder
from redpar_ros.trajectory import Trajectory
from test_replay import SHORT_LINE

DT_NS = 1_000_000  # [ns] the period of the runs (the robot's 1 kHz, SHORT_LINE's samples)


def record(path, lose=range(0)):
    """
    Record a 0.2 s idc run to ``path``, without the steps in ``lose``.

    ``lose`` holds call numbers of the recorder. Returns the plant's number of steps.
    """
    traj = Trajectory.from_dict(SHORT_LINE)
    cfg = SimConfig(strategy='idc')
    calls = []
    with SimRecorder(path, cfg, traj) as rec:
        def recorder(*args, **kwargs):
            calls.append(1)
            if len(calls) - 1 not in lose:
                rec.record(*args, **kwargs)
        result = run(cfg, trajectory=traj, recorder=recorder)
    return len(result.t) - 1


def test_a_complete_recording_lacks_nothing(tmp_path):
    steps = record(tmp_path / 'full.mcap')
    assert steps == 200
    assert gaps(tmp_path / 'full.mcap', steps, DT_NS) == []
    # one state more than the run made: said by topic
    assert gaps(tmp_path / 'full.mcap', steps + 1, DT_NS) == [
        '/redpar/joint_states: 1 of 202 stamps missing',
        '/redpar/platform_state: 1 of 202 stamps missing']


def test_lost_messages_are_found_on_every_topic(tmp_path):
    steps = record(tmp_path / 'lossy.mcap', lose=range(100, 120))
    assert gaps(tmp_path / 'lossy.mcap', steps, DT_NS) == [
        '/redpar/joint_states: 20 of 201 stamps missing',
        '/redpar/platform_state: 20 of 201 stamps missing',
        '/redpar/reference: 20 of 200 stamps missing',
        '/redpar/command: 20 of 200 stamps missing']


def test_the_demo_claims_a_domain_of_its_own():
    """
    Check that the demo takes ROS_DOMAIN_ID when set, else a domain of its own.

    ROS_DOMAIN_ID set: that one. Not set: one of 20-49 that no other process of this
    package holds (a child holds the first free one; the demo then takes another).
    """
    assert demo_domain({'ROS_DOMAIN_ID': '7'}) == 7
    code = ('import sys, time; from redpar_ros.demo import demo_domain; '
            'print(demo_domain({}), flush=True); time.sleep(30)')
    child = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    try:
        held = int(child.stdout.readline())
        mine = demo_domain({'ROS_DOMAIN_ID': ''})
        assert held in DEMO_DOMAINS and mine in DEMO_DOMAINS and mine != held
        release_domain(mine)
    finally:
        child.kill()
        child.wait()
