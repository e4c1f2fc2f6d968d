"""
ROS 2 nodes of redpar_ros: thin adapters between topics and the numerical core.

``trajectory_publisher``, ``controller`` and ``plant_simulator`` (one class
each), what they share (:mod:`redpar_ros.nodes.common`) and ``redpar-bringup``
(:mod:`redpar_ros.nodes.bringup`). See docs/nodes.md.

Imported first by each node's process (``python -m redpar_ros.nodes.NAME`` and
the console scripts, which ``ros2 run`` starts), before rclpy and numpy: a
SIGINT that comes before the node's ``main()`` has installed its own handling
(the imports take up to a second or two on a loaded machine; ``redpar-bringup``
stopping its nodes when its recorder fails sends it there, seen in CI) ends the
process at once with exit code 0, instead of a ``KeyboardInterrupt`` traceback
from whatever module was being imported. ``main()`` replaces the handler
(``common.init``), so it acts only during the start-up. It is installed also when
the process inherited SIGINT ignored, since ``main()`` honours it then too. In any
other process (pytest, a user's script importing these modules) nothing is changed.
"""

import os
import signal
import sys

#: Node programs whose ``main()`` installs its own SIGINT handling:
#: ``redpar_ros.nodes.<module>`` -> console script name. (Not ``redpar-bringup``: a
#: launcher that may have started children before its handlers are in place.)
_MAINS = {'trajectory_publisher': 'trajectory_publisher', 'controller': 'controller',
          'plant_simulator': 'plant_simulator', 'recorder': 'recorder'}


def _started_as_a_node():
    """Return True when this process is a node program of :data:`_MAINS` (by its command line)."""
    argv = list(getattr(sys, 'orig_argv', ()))
    if '-m' in argv[:-1]:
        module = argv[argv.index('-m') + 1]
        return module.startswith(f'{__name__}.') and module[len(__name__) + 1:] in _MAINS
    return os.path.basename(sys.argv[0] if sys.argv else '') in _MAINS.values()


# Also when SIGINT came ignored (a background job of a non-interactive shell has it
# so, and keeps it across exec): main() honours SIGINT whatever the parent had, as
# rclpy's own handling does, so the start-up does too - else a SIGINT sent before
# main() would be lost and the node would run on. A handler of someone else's
# (neither Python's default nor ignored) is left alone.
if _started_as_a_node() and signal.getsignal(signal.SIGINT) in (
        signal.default_int_handler, signal.SIG_IGN):
    signal.signal(signal.SIGINT, lambda _signum, _frame: os._exit(0))
