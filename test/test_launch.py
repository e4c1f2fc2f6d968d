"""
launch/redpar.launch.py, checked without launch/launch_ros (not installable here).

The file is parsed with ``ast`` (imports only from the documented launch API),
then ``generate_launch_description()`` runs against small stand-ins for
``launch``, ``launch_ros`` and ``ament_index_python`` injected in
``sys.modules``; every Node must name an installed executable (a console
script of setup.py) and params files that exist.
"""

import ast
import importlib.util
from pathlib import Path
import re
import sys
import types

import pytest

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / 'launch' / 'redpar.launch.py'
ALLOWED_IMPORTS = {
    'os': None,
    'ament_index_python.packages': {'get_package_share_directory'},
    'launch': {'LaunchDescription'},
    'launch.actions': {'DeclareLaunchArgument', 'Shutdown'},
    'launch.conditions': {'IfCondition'},
    'launch.substitutions': {'LaunchConfiguration', 'PythonExpression'},
    'launch_ros.actions': {'Node'},
}


def console_scripts():
    text = (REPO / 'setup.py').read_text()
    return set(re.findall(r"'([\w-]+) = redpar_ros\.[\w.]+:main'", text))


class Recorded:
    """Stand-in of a launch entity: keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class Substitution(Recorded):
    pass


def stub_modules():
    mods = {}
    for name in ('launch', 'launch.actions', 'launch.conditions', 'launch.substitutions',
                 'launch_ros', 'launch_ros.actions', 'ament_index_python',
                 'ament_index_python.packages'):
        mods[name] = types.ModuleType(name)
    mods['launch'].LaunchDescription = type('LaunchDescription', (Recorded,), {})
    mods['launch.actions'].DeclareLaunchArgument = type('DeclareLaunchArgument', (Recorded,), {})
    mods['launch.actions'].Shutdown = type('Shutdown', (Recorded,), {})
    mods['launch.conditions'].IfCondition = type('IfCondition', (Recorded,), {})
    mods['launch.substitutions'].LaunchConfiguration = type('LaunchConfiguration',
                                                            (Substitution,), {})
    mods['launch.substitutions'].PythonExpression = type('PythonExpression', (Substitution,), {})
    mods['launch_ros.actions'].Node = type('Node', (Recorded,), {})
    mods['ament_index_python.packages'].get_package_share_directory = lambda pkg: (
        str(REPO) if pkg == 'redpar_ros' else pytest.fail(f'unknown package {pkg}'))
    return mods


@pytest.fixture
def description(monkeypatch):
    for name, mod in stub_modules().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location('redpar_launch', LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def test_imports_only_the_documented_launch_api():
    tree = ast.parse(LAUNCH.read_text())
    assert any(isinstance(n, ast.FunctionDef) and n.name == 'generate_launch_description'
               for n in tree.body)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert all(a.name in ALLOWED_IMPORTS for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            allowed = ALLOWED_IMPORTS.get(node.module, set())
            assert allowed is not None and {a.name for a in node.names} <= allowed, node.module


def test_nodes_name_installed_executables_and_existing_params_files(description):
    entities = description.args[0]
    nodes = [e for e in entities if type(e).__name__ == 'Node']
    args = {e.args[0]: e.kwargs for e in entities if type(e).__name__ == 'DeclareLaunchArgument'}
    scripts = console_scripts()
    assert {n.kwargs['executable'] for n in nodes} == {
        'plant_simulator', 'controller', 'trajectory_publisher', 'recorder'}
    for node in nodes:
        kw = node.kwargs
        assert kw['package'] == 'redpar_ros' and kw['executable'] in scripts
        assert (REPO / 'redpar_ros' / 'nodes' / f"{kw['name']}.py").is_file() or \
            kw['name'] == 'recorder'
        for p in kw['parameters']:
            if isinstance(p, Substitution):  # LaunchConfiguration(<node>_params)
                default = args[p.args[0]]['default_value']
                assert Path(default).is_file(), default
                assert Path(default).name == f"{kw['name']}.yaml"
                assert 'ros__parameters' in Path(default).read_text()
            else:
                assert 'use_sim_time' in p
    recorder = [n for n in nodes if n.kwargs['executable'] == 'recorder'][0]
    assert type(recorder.kwargs['condition']).__name__ == 'IfCondition'
    assert args['mode']['choices'] == ['realtime', 'lockstep']
    assert args['strategy']['default_value'] == 'idc'


def test_params_files_are_ros_params_files():
    import yaml
    for name in ('plant_simulator', 'controller', 'trajectory_publisher'):
        data = yaml.safe_load((REPO / 'config' / f'{name}.yaml').read_text())
        assert list(data) == ['/**'] and 'ros__parameters' in data['/**']


def _declared(name):
    """Parameter names node ``name`` declares: its table, plus the controller's gains."""
    from redpar_ros.nodes.parameters import TABLES
    names = {row[0] for row in TABLES[name]}
    if name == 'controller':
        from redpar_ros.controllers import COMMON_PARAMS
        from redpar_ros.nodes.common import strategy_parameters
        names |= set(strategy_parameters()) | set(COMMON_PARAMS)
    return names


def _flatten(d, prefix=''):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


@pytest.mark.parametrize('name', ['plant_simulator', 'controller', 'trajectory_publisher'])
def test_params_files_set_only_declared_parameters(name):
    import yaml
    data = yaml.safe_load((REPO / 'config' / f'{name}.yaml').read_text())
    keys = set(_flatten(data['/**']['ros__parameters']))
    assert keys <= _declared(name), keys - _declared(name)


def test_launch_overrides_are_declared(description):
    for node in description.args[0]:
        if type(node).__name__ != 'Node' or node.kwargs['executable'] == 'recorder':
            continue
        overrides = set(node.kwargs['parameters'][1]) - {'use_sim_time'}
        assert overrides <= _declared(node.kwargs['name'])


def _perform(value, config):
    """
    Return what launch makes of a (stub) substitution.

    LaunchConfiguration -> its value; PythonExpression -> the expression of its
    parts' values, evaluated (launch's default namespace is the math module's).
    """
    kind = type(value).__name__
    if kind == 'LaunchConfiguration':
        return config[value.args[0]]
    if kind == 'PythonExpression':
        import math
        return eval(''.join(str(_perform(v, config)) for v in value.args[0]),  # noqa: S307
                    vars(math))
    return value


@pytest.mark.parametrize('mode,record,plant_wait,traj_wait,delay', [
    ('realtime', '', 0, 0, 1.5), ('realtime', 'run.mcap', 2, 2, 1.5),
    ('lockstep', '', 0, 0, 0.0), ('lockstep', 'run.mcap', 2, 0, 0.0)])
def test_launch_record_makes_the_loop_wait_for_the_recorder(description, mode, record,
                                                            plant_wait, traj_wait, delay):
    """
    Check that record:=FILE makes the loop wait for the recorder.

    record:=FILE sets wait_for_subscribers as redpar-bringup --record does: the plant's
    step 0 waits for the controller and the recorder, and in real time the trajectory's
    time line and the controller's first answer too (on /clock they follow the plant);
    lockstep starts the motion at 0.
    """
    config = {'mode': mode, 'record': record, 'duration': '0.0', 'start_delay': '1.5',
              'strategy': 'idc'}
    nodes = {n.kwargs['name']: n for n in description.args[0] if type(n).__name__ == 'Node'}
    over = {name: {k: _perform(v, config) for k, v in nodes[name].kwargs['parameters'][1].items()}
            for name in ('plant_simulator', 'trajectory_publisher', 'controller')}
    assert over['plant_simulator']['wait_for_subscribers'] == plant_wait
    assert over['trajectory_publisher']['wait_for_subscribers'] == traj_wait
    assert over['controller']['wait_for_subscribers'] == traj_wait  # real time, recording
    assert over['trajectory_publisher']['start_delay'] == delay
    # the motion waits for the controller's first answer (the node ignores it on /clock)
    assert over['trajectory_publisher']['wait_for_controller'] == 'controller'
    assert over['plant_simulator']['use_sim_time'] is (mode == 'lockstep')
    recorder = nodes['recorder'].kwargs['condition'].args[0]
    assert _perform(recorder, config) is bool(record)
    # a recorder that exits ends the launch (the nodes would wait for it for ever)
    assert type(nodes['recorder'].kwargs['on_exit']).__name__ == 'Shutdown'
