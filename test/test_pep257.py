"""
ament_pep257 over the package, as the ament_python template's test runs it.

ament_pep257 is pydocstyle with ROS 2's "ament" convention: every check but D100-D107 (missing
docstrings), D203, D212 and D404; so a multi-line docstring's summary is one line of its own,
on the line after the opening quotes, ending in a period, in the imperative for a function.
"""

from ament_pep257.main import main
import pytest
from test_flake8 import ROOT, SOURCES


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257(monkeypatch):
    """Run ament_pep257 on the package's sources: no error."""
    monkeypatch.chdir(ROOT)
    rc = main(argv=[str(p) for p in SOURCES])
    assert rc == 0, 'Found code style errors / warnings'


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257_reports_a_bad_docstring(tmp_path, monkeypatch, capsys):
    """Show that the convention is live: a summary on two lines, not imperative, fails."""
    bad = tmp_path / 'bad.py'
    bad.write_text('"""\nModule."""\n\n\ndef f():\n    """Returns the value\n'
                   '    of f.\n    """\n    return 1\n')
    monkeypatch.chdir(tmp_path)
    assert main(argv=[str(bad)]) == 1
    out = ''.join(capsys.readouterr())
    assert all(code in out for code in ('D205', 'D213', 'D400', 'D401')), out
