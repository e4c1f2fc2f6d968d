"""
ament_flake8 over the package, as the ament_python template's test runs it.

ament_flake8 is flake8 with ROS 2's configuration (``ament_flake8.ini``: line length 99, the
google import order, single-quoted strings, pep257 docstrings through flake8-docstrings,
flake8-builtins and flake8-comprehensions). ``colcon test`` and ``make test`` run it; a second
test checks that the configuration is live (its plugins loaded), so that a missing plugin
cannot make the first one pass by checking less.
"""

from pathlib import Path

from ament_flake8.main import main_with_errors
import pytest

#: The package's Python sources, the only ones ament_flake8 is given (not .venv, build/ ...).
ROOT = Path(__file__).resolve().parents[1]
SOURCES = [ROOT / 'redpar_ros', ROOT / 'test', ROOT / 'launch', ROOT / 'setup.py']


def test_the_sources_listed_are_all_the_python_files():
    """Check that SOURCES covers every Python file of the package outside its virtualenv."""
    skip = {'.venv', 'build', 'install', 'log', 'out', 'runs', '.git'}
    files = {p for p in ROOT.rglob('*.py')
             if not skip & set(p.relative_to(ROOT).parts[:1])
             and '__pycache__' not in p.parts and '.pytest_cache' not in p.parts}
    covered = {p for p in files if any(p == s or s in p.parents for s in SOURCES)}
    assert files and covered == files, sorted(str(p) for p in files - covered)


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8(monkeypatch):
    """Run ament_flake8 on the package's sources: no error or warning."""
    monkeypatch.chdir(ROOT)          # ament_flake8 looks for AMENT_IGNORE below the cwd
    rc, errors = main_with_errors(argv=[str(p) for p in SOURCES])
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + '\n'.join(errors)


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8_reports_what_its_plugins_check(tmp_path, monkeypatch):
    """Show that the configuration is live: a file with one fault per plugin fails."""
    bad = tmp_path / 'bad.py'
    bad.write_text('"""\nModule docstring"""\n\nimport sys\nimport os\n\n'
                   'NAME = "double"\nlist = dict()\n' + "X = '" + 'x' * 99 + "'\n")
    monkeypatch.chdir(tmp_path)
    rc, errors = main_with_errors(argv=[str(bad)])
    codes = {e.split(': ')[1].split()[0] for e in errors if e.startswith(str(bad))}
    assert rc == 1
    # pycodestyle, flake8-import-order, flake8-quotes, flake8-builtins,
    # flake8-comprehensions, flake8-docstrings
    assert {'E501', 'I100', 'Q000', 'A001', 'C408', 'D400'} <= codes, sorted(codes)
