"""The demo's check of its recordings (redpar_ros.demo.gaps), on recordings of the offline
loop: complete, and with messages lost as a recorder that falls behind loses them."""

from redpar_ros.demo import gaps
from redpar_ros.sim import SimConfig, run
from redpar_ros.simrecord import SimRecorder
from redpar_ros.trajectory import Trajectory
from test_replay import SHORT_LINE


def record(path, lose=range(0)):
    """A 0.2 s idc run recorded to ``path``, without the steps in ``lose`` (call
    numbers of the recorder); returns the plant's number of steps."""
    traj = Trajectory.from_dict(SHORT_LINE)
    cfg = SimConfig(strategy="idc")
    calls = []
    with SimRecorder(path, cfg, traj) as rec:
        def recorder(*args, **kwargs):
            calls.append(1)
            if len(calls) - 1 not in lose:
                rec.record(*args, **kwargs)
        result = run(cfg, trajectory=traj, recorder=recorder)
    return len(result.t) - 1


def test_a_complete_recording_lacks_nothing(tmp_path):
    steps = record(tmp_path / "full.mcap")
    assert steps == 200
    assert gaps(tmp_path / "full.mcap", steps) == []
    # one state more than the run made: said by topic
    assert gaps(tmp_path / "full.mcap", steps + 1) == [
        "/redpar/joint_states: 1 of 202 stamps missing",
        "/redpar/platform_state: 1 of 202 stamps missing"]


def test_lost_messages_are_found_on_every_topic(tmp_path):
    steps = record(tmp_path / "lossy.mcap", lose=range(100, 120))
    assert gaps(tmp_path / "lossy.mcap", steps) == [
        "/redpar/joint_states: 20 of 201 stamps missing",
        "/redpar/platform_state: 20 of 201 stamps missing",
        "/redpar/reference: 20 of 200 stamps missing",
        "/redpar/command: 20 of 200 stamps missing"]
