"""
The numerical core must not depend on ROS.

Every module of redpar_ros/ except redpar_ros/nodes/ is plain numpy/scipy
(docs/api-contracts.md): it never imports rclpy, a ROS interface package
(``*_msgs``, ``*_interfaces`` such as builtin_interfaces) or rosidl, neither at
module level nor inside a function, nor through importlib / __import__ with a
literal name.
"""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / 'redpar_ros'
ROS_ONLY_DIRS = {PACKAGE / 'nodes'}

FORBIDDEN_EXACT = {'rclpy', 'rosbag2_py', 'launch_ros'}


def is_ros_module(name):
    """Return True when the absolute module name ``name`` belongs to ROS."""
    top = name.split('.')[0]
    return (top in FORBIDDEN_EXACT
            or top.endswith('_msgs')
            or top.endswith('_interfaces')
            or top.startswith('rosidl'))


def _literal_import_target(call):
    """Get the module name of ``importlib.import_module('x')`` / ``__import__('x')``, else None."""
    func = call.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, 'id', None)
    if name not in ('import_module', '__import__') or not call.args:
        return None
    first = call.args[0]
    if isinstance(first, ast.Constant) and isinstance(first.value, str):
        return first.value
    return None


def ros_imports(source, filename='<string>'):
    """(line, module) of every ROS import anywhere in ``source``."""
    found = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:  # relative imports stay in redpar_ros
                names = [node.module]
        elif isinstance(node, ast.Call):
            target = _literal_import_target(node)
            if target:
                names = [target]
        found.extend((node.lineno, n) for n in names if is_ros_module(n))
    return found


def core_modules():
    files = []
    for path in sorted(PACKAGE.rglob('*.py')):
        if any(d == path or d in path.parents for d in ROS_ONLY_DIRS):
            continue
        files.append(path)
    return files


def test_core_modules_are_found():
    files = core_modules()
    assert PACKAGE / '__init__.py' in files
    assert not any('nodes' in p.relative_to(PACKAGE).parts for p in files)


@pytest.mark.parametrize('path', core_modules(), ids=lambda p: str(p.relative_to(REPO)))
def test_core_module_does_not_import_ros(path):
    bad = ros_imports(path.read_text(encoding='utf-8'), filename=str(path))
    assert not bad, '%s imports ROS (core must be plain numpy/scipy): %s' % (
        path.relative_to(REPO), ', '.join('line %d: %s' % b for b in bad))


@pytest.mark.parametrize('snippet', [
    'import rclpy',
    'import rclpy.node as n',
    'from rclpy.node import Node',
    'from std_msgs.msg import Float64MultiArray',
    'import sensor_msgs.msg',
    'from builtin_interfaces.msg import Time',
    'from rcl_interfaces.msg import ParameterDescriptor',
    'from rosidl_runtime_py import message_to_ordereddict',
    'def f():\n    import trajectory_msgs.msg\n',
    'try:\n    import rclpy\nexcept ImportError:\n    pass\n',
    "import importlib\nm = importlib.import_module('geometry_msgs.msg')\n",
    "m = __import__('rclpy')",
])
def test_checker_flags_ros_imports(snippet):
    assert ros_imports(snippet)


@pytest.mark.parametrize('snippet', [
    'import numpy as np',
    'from scipy import linalg',
    'from . import model',
    'from .msgs import something',
    'import yaml, osqp, mcap',
    'from mcap_ros2.writer import Writer',
    'from ament_index_python.packages import get_package_share_directory',
])
def test_checker_accepts_plain_imports(snippet):
    assert not ros_imports(snippet)
