"""
ROS domain claims between processes on one machine, and children that die with us.

The node tests and the ROS loop benchmark start real node processes. Each run
needs a ROS graph of its own, so that two test sessions (or a test session
and a benchmark) on one machine never see each other's topics: it takes a
``ROS_DOMAIN_ID`` that no other process holds. A claim is an exclusive
``flock`` on ``<tmp>/redpar_ros_test_domain_<id>.lock``, held until released
or until the process ends (the kernel drops the lock of a killed process, so
a crashed run never blocks a domain).

Ranges in use: 20-49 ``redpar-demo`` (``make demo``) when ROS_DOMAIN_ID is not
set, 50-79 node tests (``test/test_nodes_*``), 80-89 recorder and
replay tests, 90-99 fault tests, the network-namespace test and
``redpar_ros.nodes.bench_loop``.

No ROS import: this module is part of the core.
"""

from __future__ import annotations

import fcntl
from pathlib import Path
import sys
import tempfile

__all__ = ['claim_domain', 'release_domain', 'lock_path', 'DIE_WITH_PARENT',
           'DIE_WITH_PARENT_CODE']

_LOCKS: dict[int, object] = {}

#: ``python -c DIE_WITH_PARENT_CODE ARGS...`` runs ``python ARGS...`` in a
#: process that gets SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``,
#: Linux): a killed test run leaves no orphan node holding a domain.
DIE_WITH_PARENT_CODE = ('import ctypes, os, signal, sys; '
                        'ctypes.CDLL(None).prctl(1, signal.SIGTERM); '
                        'os.execv(sys.executable, [sys.executable] + sys.argv[1:])')
#: Command prefix: ``DIE_WITH_PARENT + ["-m", module, ...]``.
DIE_WITH_PARENT = [sys.executable, '-c', DIE_WITH_PARENT_CODE]


def lock_path(domain: int) -> Path:
    """Return the lock file of ``domain``."""
    return Path(tempfile.gettempdir()) / f'redpar_ros_test_domain_{int(domain)}.lock'


def claim_domain(preferred: int | None = None, ids=range(50, 100)) -> int:
    """
    Claim a ROS_DOMAIN_ID of ``ids`` that no other process holds, ``preferred`` first.

    Parameters
    ----------
    preferred : int, optional
        Tried first (it need not be in ``ids``).
    ids : iterable of int
        The other candidates, in order.

    Returns
    -------
    int
        The domain, held until :func:`release_domain` or the end of the process.
        A domain this process already holds is not returned again.

    Raises
    ------
    RuntimeError
        When every candidate is held.

    """
    ids = list(ids)
    candidates = ([preferred] if preferred is not None else []) + \
        [d for d in ids if d != preferred]
    for domain in candidates:
        if domain in _LOCKS:
            continue
        lock = open(lock_path(domain), 'w')
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            lock.close()
            continue
        _LOCKS[domain] = lock
        return domain
    raise RuntimeError(f'no free ROS domain in {candidates} (held by other processes: '
                       f'see {lock_path(0).parent}/redpar_ros_test_domain_*.lock)')


def release_domain(domain: int) -> None:
    """Release a domain claimed by :func:`claim_domain` (nothing if not held)."""
    lock = _LOCKS.pop(domain, None)
    if lock is not None:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
