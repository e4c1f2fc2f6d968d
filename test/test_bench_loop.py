"""
Tests of the ROS loop benchmark's own figures (redpar_ros.nodes.bench_loop), without ROS.

The late cycles and latencies from a made-up time line, checked against a
cycle-by-cycle count written out independently, and the machine's busy time
against the sum over every process.
"""

import json
import os
import time

import numpy as np
import pytest
from redpar_ros.nodes.bench_loop import CLK_TCK, DT_NS, LATE_FACTOR, loop_metrics, machine_busy


def timeline(seed=3, n=2000):
    """
    Observer rows of a 1 kHz loop with every kind of fault, and what each period is.

    Returns (js, cmd, t0, t1, truth); rows are (header stamp, source time, received
    time) [ns]; truth: per period, the publication time (or None) and the command's
    publication time (or None).
    """
    rng = np.random.default_rng(seed)
    origin = 1_700_000_000_000_000_000  # the system clock, as the observer's timestamps
    pub, cmd_at = [], []
    for k in range(n):
        stamp = origin + k * DT_NS
        p = stamp + int(rng.integers(20_000, 120_000))  # published 20-120 us after its stamp
        r = rng.random()
        if r < 0.01:
            p = None  # never published (a skipped period)
        elif r < 0.02:
            p = stamp + int(rng.integers(600_000, 900_000))  # published very late
        c = None
        if p is not None:
            c = p + int(rng.integers(150_000, 400_000))  # answered 0.15-0.4 ms later
            u = rng.random()
            if u < 0.02:
                c = None  # never answered
            elif u < 0.05:
                c = stamp + DT_NS + int(rng.integers(1, 500_000))  # after its deadline
        pub.append(p)
        cmd_at.append(c)
    js, cmd = [], []
    for k, (p, c) in enumerate(zip(pub, cmd_at)):
        stamp = origin + k * DT_NS
        if p is not None:
            js.append((stamp, p, p + 30_000))
            if k % 97 == 0:  # received twice (two transports): counted once
                js.append((stamp, p, p + 60_000))
        if c is not None:
            cmd.append((stamp, c, c + 40_000))
            if k % 89 == 0:  # the same command re-sent later: the first one counts
                cmd.append((stamp, c + 2 * DT_NS, c + 2 * DT_NS + 40_000))
    # states outside the window: not counted
    js = [(origin - 5 * DT_NS, origin - 5 * DT_NS + 50_000, origin)] + js
    js.append((origin + (n + 5) * DT_NS, origin + (n + 5) * DT_NS + 50_000,
               origin + (n + 6) * DT_NS))
    t0, t1 = origin, origin + n * DT_NS + 1_000_000
    order = np.random.default_rng(seed + 1).permutation(len(js))  # any arrival order
    return (np.array(js, dtype=np.int64)[order], np.array(cmd, dtype=np.int64), t0, t1,
            (origin, pub, cmd_at))


def test_late_cycles_and_latency_equal_a_cycle_by_cycle_count():
    js, cmd, t0, t1, (origin, pub, cmd_at) = timeline()
    m = loop_metrics(js, cmd, t0, t1)
    # The periods from the first to the last published state of the window, one by one.
    first = next(k for k, p in enumerate(pub) if p is not None)
    last = max(k for k, p in enumerate(pub) if p is not None)
    late = unpublished = late_period = missed = unanswered = 0
    latency, periods, previous = [], [], None
    for k in range(first, last + 1):
        p, c = pub[k], cmd_at[k]
        stamp = origin + k * DT_NS
        if p is None:
            unpublished += 1
            late += 1
            continue
        slow = previous is not None and p - previous > LATE_FACTOR * DT_NS
        if previous is not None:
            periods.append((p - previous) * 1e-6)
        previous = p
        in_time = c is not None and c <= stamp + DT_NS
        late_period += slow
        missed += not in_time
        unanswered += c is None
        late += slow or not in_time
        if c is not None:
            latency.append((c - p) * 1e-6)
    n = last - first + 1
    assert m['cycles'] == n
    assert m['states'] == n - unpublished
    assert m['late_fraction'] == pytest.approx(late / n, abs=1e-12)
    assert m['unpublished_fraction'] == pytest.approx(unpublished / n, abs=1e-12)
    assert m['late_period_fraction'] == pytest.approx(late_period / n, abs=1e-12)
    assert m['deadline_miss_fraction'] == pytest.approx(missed / n, abs=1e-12)
    # (of the states published)
    assert m['unanswered_fraction'] == pytest.approx(unanswered / (n - unpublished), abs=1e-12)
    assert m['latency_ms']['median'] == pytest.approx(np.median(latency), abs=1e-6)
    assert m['latency_ms']['max'] == pytest.approx(max(latency), abs=1e-9)
    assert m['period_ms']['max'] == pytest.approx(max(periods), abs=1e-9)
    assert m['latency_arrival_ms']['median'] == pytest.approx(np.median(latency) + 0.04,
                                                              abs=1e-6)
    # what the made-up faults amount to: about 1 % + 1 % + 2 % + 3 % of the periods late
    assert 0.04 < m['late_fraction'] < 0.12


def test_a_loop_on_time_has_no_late_cycle():
    origin = 1_700_000_000_000_000_000
    stamps = origin + DT_NS * np.arange(500, dtype=np.int64)
    js = np.stack([stamps, stamps + 50_000, stamps + 80_000], axis=1)
    cmd = np.stack([stamps, stamps + 250_000, stamps + 280_000], axis=1)
    m = loop_metrics(js, cmd, origin, origin + 500 * DT_NS)
    assert m['late_fraction'] == 0.0 and m['cycles'] == 500
    assert m['latency_ms']['median'] == pytest.approx(0.2) and m['latency_ms']['p99'] == \
        pytest.approx(0.2)
    assert m['period_ms']['max'] == pytest.approx(1.0)
    with pytest.raises(RuntimeError, match='only 1 states'):
        loop_metrics(js[:1], cmd, origin, origin + 500 * DT_NS)


def duty_loop(busy, seconds):
    """Busy ``busy`` s of every 1 ms (absolute deadlines), for ``seconds``."""
    end = nxt = time.monotonic()
    end += seconds
    while time.monotonic() < end:
        stop = time.perf_counter() + busy
        while time.perf_counter() < stop:
            pass
        nxt += 1e-3
        time.sleep(max(0.0, nxt - time.monotonic()))


def all_processes_cpu():
    """Return utime + stime [s] of every process now (pid -> seconds)."""
    out = {}
    for pid in os.listdir('/proc'):
        if pid.isdigit():
            try:
                with open(f'/proc/{pid}/stat') as f:
                    fields = f.read().rsplit(')', 1)[1].split()
            except OSError:
                continue
            out[pid] = (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


@pytest.mark.realtime
@pytest.mark.parametrize('busy_ms', [0.3, 0.6])
def test_machine_busy_time_is_not_aliased_by_a_1khz_loop(busy_ms):
    """
    Check that the machine's busy time is not aliased by a 1 kHz loop.

    This process busy ``busy_ms`` of every 1 ms for 3 s, sampling the machine around
    it: its busy time equals the sum over every process. The kernel's tick-sampled
    user/system fields (the bench's figure before) gave 1-18 % for the 0.3 ms loop and
    96-101 % for the 0.6 ms one (34 and 65 % by the processes' own accounting).
    """
    if not os.path.exists('/proc/stat'):
        pytest.skip('no /proc/stat')
    c0, b0, w0 = all_processes_cpu(), machine_busy(), time.monotonic()
    duty_loop(busy_ms * 1e-3, 3.0)
    c1, b1, w1 = all_processes_cpu(), machine_busy(), time.monotonic()
    wall = w1 - w0
    busy = 100.0 * (b1[0] - b0[0]) / wall
    assert (b1[1] - b0[1]) / wall == pytest.approx(os.cpu_count(), rel=0.01)
    procs = 100.0 * sum(c1[p] - c0.get(p, 0.0) for p in c1) / wall
    me = str(os.getpid())
    mine = 100.0 * (c1[me] - c0[me]) / wall
    print(f'\nthis process {mine:.1f} %, every process {procs:.1f} %, machine busy '
          f'{busy:.1f} % (of one core)')
    assert busy >= mine - 5.0
    assert abs(busy - procs) < 15.0
    if not mine > 80.0 * busy_ms:  # the loop did not load the machine as meant: other
        # processes took the cores (seen with two busy loops: 47.9 % for the 0.6 ms loop)
        pytest.skip(f'this process got {mine:.1f} % of a core, not the {100 * busy_ms:.0f} % '
                    f'of its duty: the machine is loaded (load {os.getloadavg()[0]:.1f}); '
                    f'every process {procs:.1f} %, machine busy {busy:.1f} %')


def test_the_floors_report_what_they_measured():
    """
    Check that the timer floors report every figure they measured.

    The bare floor and the floor with fixed work per period: every figure is there,
    in range and consistent with the others (not their values: wall-clock times).
    """
    from redpar_ros.nodes.bench_loop import floor_text, timer_floor
    bare = timer_floor(0.2)
    work = timer_floor(0.2, work=2e-4)
    for f in (bare, work):
        assert 0.0 <= f['late_fraction'] <= 1.0 and f['priority'] == 'none'
        lat = f['lateness_ms']
        assert lat['median'] <= lat['p99'] <= lat['p99.9'] <= lat['max']
    assert 'work_ms' not in bare and 'the on-time share cannot exceed' in floor_text(bare)
    w = work['work_ms']
    assert 0.0 < w['median'] <= w['p99'] <= w['max'] and work['work_iterations'] >= 1
    assert 0.0 <= work['slow_fraction'] <= 0.5  # above 1.5x the median: not half of them
    text = floor_text(work)
    assert f"{w['median']:.2f} ms of fixed Python work" in text and 'cannot be on time' in text


# ------------------------------------------------------------------------ the commands' options
def _one_error_line(capsys, prog):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f'{prog}: error: '), err
    assert 'Traceback' not in err
    return lines[0]


@pytest.mark.parametrize('argv, match', [
    (['--rt-priority', '500'], '--rt-priority must be 0 (normal scheduling) or a SCHED_FIFO '
                               'priority 2-99, got 500'),
    (['--rt-priority', '-3'], '--rt-priority'),
    (['--ros-quiet', '500'], '--ros-quiet must be a percentage in (0, 100], got 500'),
    (['--ros-quiet', 'nan'], '--ros-quiet'),
    (['--horizon-steps', '-1'], '--horizon-steps must be >= 0'),
    (['--ros-duration', '0'], '--ros-duration'),
    (['--ros-duration', 'inf'], '--ros-duration'),
    (['--soak', 'nan'], '--soak'),
    (['--calls', '0'], '--calls must be >= 1'),
])
def test_redpar_bench_refuses_bad_options_before_running(tmp_path, capsys, argv, match):
    from redpar_ros import bench
    out = tmp_path / 'results.json'
    assert bench.main(argv + ['--only', 'model', '--out', str(out)]) == 2
    assert match in _one_error_line(capsys, 'redpar-bench')
    assert capsys.readouterr().out == '' and not out.exists()  # nothing ran


@pytest.mark.parametrize('content, match', [
    ('{"model_us": {"forward', 'not a JSON results file'),
    ('[1, 2]', 'holds a JSON list, not an object of results'),
    (b'\xff\xfe', 'not a JSON results file'),
])
def test_a_results_file_that_is_not_an_object_is_refused(tmp_path, capsys, content, match):
    """Not replaced: a merge into it would lose its keys."""
    from redpar_ros import bench
    out = tmp_path / 'results.json'
    if isinstance(content, bytes):
        out.write_bytes(content)
    else:
        out.write_text(content)
    before = out.read_bytes()
    assert bench.main(['--quick', '--calls', '1', '--out', str(out)]) == 2
    assert match in _one_error_line(capsys, 'redpar-bench')
    with pytest.raises(bench.ResultsError, match=match):
        bench.write_results(out, {'x': 1})
    assert out.read_bytes() == before and not (tmp_path / 'results.json.tmp').exists()


def test_a_results_folder_is_refused_without_a_stray_file(tmp_path, capsys):
    from redpar_ros import bench
    folder = tmp_path / 'results'
    folder.mkdir()
    for out, match in ((folder, 'is a directory, not a results file'),
                       (tmp_path / 'missing' / 'r.json', 'is not a directory')):
        assert bench.main(['--quick', '--calls', '1', '--out', str(out)]) == 2
        assert match in _one_error_line(capsys, 'redpar-bench')
        with pytest.raises(bench.ResultsError, match=match):
            bench.write_results(out, {'x': 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ['results']
    assert not any(folder.iterdir())


def test_results_are_merged_into_an_object(tmp_path):
    from redpar_ros import bench
    out = tmp_path / 'results.json'
    bench.write_results(out, {'a': {'x': 1}, 'b': 2})
    merged = bench.write_results(out, {'a': {'y': 3}})
    assert merged == {'a': {'x': 1, 'y': 3}, 'b': 2}
    assert json.loads(out.read_text()) == merged
    assert sorted(p.name for p in tmp_path.iterdir()) == ['results.json']


@pytest.mark.parametrize('argv, match', [
    (['--rt-priority', '500'], '--rt-priority'),
    (['--quiet', '500'], '--quiet must be a percentage'),
    (['--duration', 'nan'], '--duration'),
    (['--warmup', '-1'], '--warmup'),
    (['--soak', '-5'], '--soak'),
    (['--floor', '0'], '--floor'),
])
def test_bench_loop_refuses_bad_options_before_running(tmp_path, capsys, argv, match):
    from redpar_ros.nodes import bench_loop
    out = tmp_path / 'results.json'
    assert bench_loop.main(argv + ['--out', str(out)]) == 2
    assert match in _one_error_line(capsys, bench_loop.PROG)
    assert not out.exists()
    out.write_text('[]')
    assert bench_loop.main(['--costs', '--out', str(out)]) == 2
    assert 'not an object of results' in _one_error_line(capsys, bench_loop.PROG)
    assert out.read_text() == '[]'
