"""
redpar_ros builds as an ament_python package with colcon.

colcon (from the venv) builds the checkout into a temporary folder; nothing is
written into the repository (no build/, install/ or log/).  The installed tree
must have what `ros2 run` / `ros2 launch` rely on: the ament index marker,
package.xml, the config files and every console script of setup.py in
lib/redpar_ros/.
"""

import ast
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import sysconfig

import pytest

REPO = Path(__file__).resolve().parent.parent
PKG = 'redpar_ros'
TIMEOUT_S = 180


def setup_py_console_scripts():
    """Names of setup.py's console_scripts, parsed (not imported) from setup.py."""
    tree = ast.parse((REPO / 'setup.py').read_text(encoding='utf-8'))
    assignments = {}
    for node in tree.body:
        if isinstance(node, ast.Assign):
            for target in node.targets:
                if isinstance(target, ast.Name):
                    assignments[target.id] = node.value
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            for kw in node.keywords:
                if kw.arg == 'entry_points':
                    value = kw.value
                    if isinstance(value, ast.Name):
                        value = assignments[value.id]
                    specs = ast.literal_eval(value)['console_scripts']
                    return [spec.split('=', 1)[0].strip() for spec in specs]
    raise AssertionError('no setup(entry_points=...) in setup.py')


def colcon_executable():
    candidate = Path(sys.executable).parent / 'colcon'
    if candidate.is_file():
        return str(candidate)
    found = shutil.which('colcon')
    if not found:
        pytest.fail("colcon not found next to %s nor on PATH; run 'make venv'" % sys.executable)
    return found


def run_colcon(args, tmp):
    env = dict(os.environ)
    env['COLCON_HOME'] = str(tmp / 'colcon_home')  # no user defaults/mixins
    env.pop('COLCON_DEFAULTS_FILE', None)
    proc = subprocess.run([colcon_executable(), '--log-base', str(tmp / 'log')] + args,
                          cwd=str(tmp), env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, 'colcon %s failed (%d)\nstdout:\n%s\nstderr:\n%s' % (
        ' '.join(args), proc.returncode, proc.stdout, proc.stderr)
    return proc


@pytest.fixture(scope='module')
def colcon_build(tmp_path_factory):
    """Build once into a temporary folder; return the install prefix of redpar_ros."""
    tmp = tmp_path_factory.mktemp('colcon')
    before = {name: (REPO / name).exists() for name in ('build', 'install', 'log')}
    run_colcon(['build', '--base-paths', str(REPO), '--packages-select', PKG,
                '--build-base', str(tmp / 'build'), '--install-base', str(tmp / 'install'),
                '--executor', 'sequential', '--event-handlers', 'console_cohesion+'], tmp)
    created = [name for name, existed in before.items()
               if not existed and (REPO / name).exists()]
    assert not created, 'colcon build wrote into the repository: %s' % created
    return tmp / 'install' / PKG


def test_setup_py_declares_console_scripts():
    scripts = setup_py_console_scripts()
    assert scripts and len(scripts) == len(set(scripts))
    assert 'controller' in scripts and 'redpar-sim' in scripts


def test_package_xml_is_valid():
    catkin_pkg = pytest.importorskip('catkin_pkg.package')
    warnings = []
    package = catkin_pkg.parse_package(str(REPO), warnings=warnings)
    package.validate(warnings=warnings)
    assert package.name == PKG
    assert package.get_build_type() == 'ament_python'
    assert not warnings, warnings
    import redpar_ros
    setup_version = re.search(r"version='([^']+)'", (REPO / 'setup.py').read_text()).group(1)
    assert package.version == redpar_ros.__version__ == setup_version


def test_colcon_list_identifies_ament_python(tmp_path):
    out = run_colcon(['list', '--base-paths', str(REPO)], tmp_path).stdout
    lines = [line for line in out.splitlines() if line.split()[:1] == [PKG]]
    assert lines, out
    assert '(ros.ament_python)' in lines[0], out


def test_ament_index_marker_installed(colcon_build):
    marker = colcon_build / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    assert marker.is_file()


def test_package_xml_and_config_installed(colcon_build):
    share = colcon_build / 'share' / PKG
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'robot.yaml').is_file()


def test_console_scripts_installed(colcon_build):
    lib = colcon_build / 'lib' / PKG
    missing = [name for name in setup_py_console_scripts() if not (lib / name).is_file()]
    assert not missing, 'not in %s: %s (found %s)' % (
        lib, missing, sorted(p.name for p in lib.iterdir()) if lib.is_dir() else 'nothing')


def test_installed_package_finds_its_share_dir(colcon_build):
    """In the colcon install, share_dir() resolves through the ament index."""
    site = sorted(colcon_build.glob('lib/python3*/site-packages'))
    assert site, 'no site-packages under %s' % colcon_build
    env = dict(os.environ)
    env['PYTHONPATH'] = str(site[0])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(colcon_build)] + [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p])
    code = ('import redpar_ros; print(redpar_ros.__file__); '
            "print(redpar_ros.config_path('robot.yaml'))")
    proc = subprocess.run([sys.executable, '-c', code],
                          cwd=str(colcon_build), env=env, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    module_file, robot_yaml = proc.stdout.split()
    assert Path(module_file).is_relative_to(colcon_build), module_file
    assert Path(robot_yaml) == colcon_build / 'share' / PKG / 'config' / 'robot.yaml'


def test_installed_package_has_the_c_path(colcon_build):
    """Check that colcon built the C extensions (the model's, GPC's) into the install, used."""
    cc = (sysconfig.get_config_var('CC') or 'cc').split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f'no C compiler ({cc}): the package is built without its C path')
    site = sorted(colcon_build.glob('lib/python3*/site-packages'))
    for ext in ('_dynamics', '_gpc'):
        assert sorted(site[0].glob(f'redpar_ros/{ext}*.so')), f'no {ext} extension installed'
    env = dict(os.environ, PYTHONPATH=str(site[0]))
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(colcon_build)] + [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p])
    env.pop('REDPAR_PURE_PYTHON', None)
    code = ('from redpar_ros import _dynamics, _gpc, model; from redpar_ros.controllers import '
            'make_controller; print(_dynamics.__file__, _gpc.__file__); '
            'm = model.RobotModel.default(); print(m.accelerated); '
            'print(make_controller("gpc", m, 0.001)._c is _gpc)')
    proc = subprocess.run([sys.executable, '-c', code], cwd=str(colcon_build), env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    ext_file, gpc_file, accelerated, gpc_c = proc.stdout.split()
    assert Path(ext_file).is_relative_to(colcon_build), proc.stdout
    assert Path(gpc_file).is_relative_to(colcon_build), proc.stdout
    assert accelerated == 'True' and gpc_c == 'True', proc.stdout
