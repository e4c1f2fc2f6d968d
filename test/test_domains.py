"""Domain claims exclude each other across processes and are released."""

import os
import signal
import subprocess
import sys
import time

import pytest
from redpar_ros.domains import claim_domain, DIE_WITH_PARENT, lock_path, release_domain

IDS = range(40, 44)   # outside the ranges the node tests use


def hold_in_child(domain):
    """Start a child process that claims ``domain`` and holds it until killed."""
    code = ('import sys, time; from redpar_ros.domains import claim_domain; '
            f'd = claim_domain({domain}, ids=[]); print(d, flush=True); time.sleep(60)')
    child = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    assert int(child.stdout.readline()) == domain
    return child


def test_a_domain_held_elsewhere_is_skipped_and_freed_when_the_holder_dies():
    child = hold_in_child(40)
    try:
        d = claim_domain(40, ids=IDS)
        assert d != 40 and d in IDS
        release_domain(d)
    finally:
        child.kill()
        child.wait()
    d = claim_domain(40, ids=IDS)        # the kernel dropped the dead child's lock
    assert d == 40 and lock_path(40).exists()
    release_domain(d)


def test_claims_in_one_process_are_distinct_and_exhaustion_is_an_error():
    got = [claim_domain(ids=IDS) for _ in IDS]
    try:
        assert sorted(got) == list(IDS)
        with pytest.raises(RuntimeError, match='no free ROS domain'):
            claim_domain(ids=IDS)
    finally:
        for d in got:
            release_domain(d)
    release_domain(99999)                # not held: nothing happens


def test_children_die_with_their_parent(tmp_path):
    """A grandchild started with DIE_WITH_PARENT ends when its parent is killed."""
    pid_file = tmp_path / 'pid'
    parent = subprocess.Popen([sys.executable, '-c', (
        'import subprocess, sys, time; '
        f"p = subprocess.Popen({DIE_WITH_PARENT!r} + ['-c', 'import time; time.sleep(60)']); "
        f"open({str(pid_file)!r}, 'w').write(str(p.pid)); time.sleep(60)")])
    for _ in range(400):
        if pid_file.exists() and pid_file.read_text():
            break
        time.sleep(0.05)
    grandchild = int(pid_file.read_text())
    # wait until it has set its death signal and exec'd the target (its command line
    # then is the target's), else killing the parent first would be a race
    for _ in range(400):
        try:
            with open(f'/proc/{grandchild}/cmdline', 'rb') as f:
                cmdline = f.read()
            if b'time.sleep(60)' in cmdline and b'prctl' not in cmdline:
                break
        except FileNotFoundError:
            break
        time.sleep(0.05)
    parent.kill()
    parent.wait()
    for _ in range(200):
        try:
            with open(f'/proc/{grandchild}/stat') as f:
                state = f.read().rsplit(')', 1)[1].split()[0]
        except FileNotFoundError:
            break
        if state == 'Z':
            break
        time.sleep(0.05)
    else:
        os.kill(grandchild, signal.SIGKILL)
        pytest.fail('the grandchild outlived its parent')
