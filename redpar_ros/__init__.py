"""redpar_ros: control of a redundantly actuated planar parallel robot (4-RRR) with ROS 2."""

import os
from pathlib import Path
import site
import sys

# The core works on matrices of at most a few hundred entries, where BLAS
# threads only add latency (and, on a loaded 2-core machine, stalls of
# milliseconds). One thread unless the user asks otherwise; this must run
# before numpy is first imported, which every submodule does.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

__version__ = '0.1.0'

PACKAGE_NAME = 'redpar_ros'

__all__ = ['__version__', 'PACKAGE_NAME', 'share_dir', 'config_path']


def _ament_share_dir():
    """Share directory from the ament index, or None (no ROS, or not registered)."""
    try:  # lazy and optional: the numerical core must work without ROS
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        path = Path(get_package_share_directory(PACKAGE_NAME))
    except Exception:  # PackageNotFoundError, or a malformed AMENT_PREFIX_PATH
        return None
    return path if path.is_dir() else None


def _source_root():
    """Return the source checkout root (parent of redpar_ros/, where config/ lives), or None."""
    root = Path(__file__).resolve().parent.parent
    return root if (root / 'config').is_dir() else None


def _prefix_share_dirs():
    """Where a plain ``pip install`` puts setup.py's data_files (<prefix>/share/redpar_ros)."""
    prefixes = [sys.prefix, getattr(site, 'USER_BASE', None)]
    return [Path(p) / 'share' / PACKAGE_NAME for p in prefixes if p]


def share_dir():
    """
    Return the package's share directory as a :class:`pathlib.Path`.

    Looked up, in this order:

    1. the ament index (``ament_index_python.get_package_share_directory``), i.e. a
       colcon install that has been sourced; skipped when ament_index_python is not
       importable;
    2. the source checkout root (the parent of the ``redpar_ros/`` directory), when it
       has a ``config/`` folder;
    3. ``<prefix>/share/redpar_ros`` of a plain ``pip install`` (sys.prefix, then the
       user base).

    Raises FileNotFoundError naming the places searched when none exists.
    """
    found = _ament_share_dir()
    if found is not None:
        return found
    found = _source_root()
    if found is not None:
        return found
    candidates = _prefix_share_dirs()
    for candidate in candidates:
        if (candidate / 'config').is_dir():
            return candidate
    searched = ['ament index (AMENT_PREFIX_PATH=%r)' % os.environ.get('AMENT_PREFIX_PATH', ''),
                str(Path(__file__).resolve().parent.parent)] + [str(c) for c in candidates]
    raise FileNotFoundError('share directory of %s not found; searched: %s'
                            % (PACKAGE_NAME, '; '.join(searched)))


def config_path(name):
    """Return ``share_dir() / "config" / name`` (the file need not exist)."""
    return share_dir() / 'config' / name
