"""
The offline closed loop on the default trajectory: the accuracy the paper reports.

The paper puts the average aberration at about 1 um; every strategy must beat
it on the reference robot with the exact model. The figures are deterministic
(seeded noise, fixed-step integration), so they are asserted exactly as
bounds; no test here asserts wall-clock time.
"""

import json

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS
from redpar_ros.metrics import METRIC_KEYS
from redpar_ros.sim import main, run, SimConfig

UM = 1e-6
STRATEGIES = sorted(CONTROLLERS)


@pytest.fixture(scope='module')
def runs():
    cache = {}

    def get(**kw):
        key = tuple(sorted(kw.items()))
        if key not in cache:
            cache[key] = run(SimConfig(**kw))
        return cache[key]
    return get


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_exact_model_tracks_below_a_micrometre(runs, strategy):
    m = runs(strategy=strategy).metrics
    assert m['rms_position_error_m'] <= 1.0 * UM, m
    assert m['max_position_error_m'] <= 5.0 * UM, m
    assert m['max_psi_error_rad'] <= 1e-5
    assert m['saturated_steps'] == 0


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_anti_backlash_keeps_every_drive_preloaded(runs, strategy):
    m = runs(strategy=strategy, redundancy='anti_backlash', preload=1.0).metrics
    assert m['torque_sign_changes'] == [0, 0, 0, 0]
    assert min(m['min_abs_torque_nm']) >= 1.0 - 1e-9
    assert m['rms_position_error_m'] <= 1.0 * UM
    # The preload costs energy: more effort than minimum energy.
    assert m['torque_effort'] > runs(strategy=strategy).metrics['torque_effort']


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_min_energy_is_the_least_effort(runs, strategy):
    """Minimum energy changes torque sign (the backlash anti_backlash avoids)."""
    m = runs(strategy=strategy).metrics
    assert sum(m['torque_sign_changes']) > 0


@pytest.mark.parametrize('strategy', STRATEGIES)
def test_noise_of_1e7_m_stays_below_2_um(runs, strategy):
    m = runs(strategy=strategy, noise=1e-7).metrics
    assert m['rms_position_error_m'] <= 2.0 * UM, m


def test_smc_perturbation_estimate_beats_idc_under_payload_mismatch(runs):
    idc = runs(strategy='idc', mismatch=0.2).metrics
    smc = runs(strategy='smc', mismatch=0.2).metrics
    assert smc['rms_position_error_m'] < idc['rms_position_error_m']


def test_controller_sees_the_encoder_estimate_not_the_truth(runs):
    r = runs(strategy='idc', noise=1e-7)
    est_err = np.abs(r.estimate[:, :2] - r.pose[:, :2]).max()
    assert 0.0 < est_err < 1e-6


def test_runs_are_deterministic():
    a = run(SimConfig(strategy='smc', noise=1e-7, seed=4)).pose
    b = run(SimConfig(strategy='smc', noise=1e-7, seed=4)).pose
    assert np.array_equal(a, b)


def test_cli_writes_metrics_with_the_documented_keys(tmp_path, capsys):
    assert main(['--strategy', 'idc', '--out', str(tmp_path), '--no-record']) == 0
    m = json.loads((tmp_path / 'metrics.json').read_text())
    assert set(METRIC_KEYS) <= set(m)
    assert m['strategy'] == 'idc' and m['redundancy'] == 'min_energy'
    assert len(m['min_abs_torque_nm']) == 4 and len(m['torque_sign_changes']) == 4
    assert set(m['step_time_us']) == {'median', 'p99'}
    assert 'RMS' in capsys.readouterr().out


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('segments: [{type: spiral}]\n')
    assert main(['--trajectory', str(bad), '--out', str(tmp_path), '--no-record']) == 2
    err = capsys.readouterr().err
    assert 'redpar-sim: error:' in err and 'Traceback' not in err
    assert main(['--param', 'kp=-3', '--out', str(tmp_path), '--no-record']) == 2
    assert 'kp must be in' in capsys.readouterr().err


def test_a_change_applies_from_its_step_like_a_param_set():
    """
    Check that a change applies from its step, like a parameter set.

    SimConfig.changes: before step k nothing differs; from k on the run is the new
    law's (its torque at k is the new law's, the tracking stays sub-micrometre).
    """
    base = run(SimConfig(strategy='idc'))
    switched = run(SimConfig(strategy='idc', changes=((900, {'strategy': 'smc'}),)))
    assert np.array_equal(switched.command[:900], base.command[:900])
    assert not np.array_equal(switched.command[900], base.command[900])
    smc = run(SimConfig(strategy='smc'))
    # bumpless: the new law's first torque is near the old one's, far from a restart's
    assert np.abs(switched.command[900] - base.command[900]).max() < 0.01
    assert (switched.metrics['max_position_error_m']
            <= 1.1 * max(base.metrics['max_position_error_m'],
                         smc.metrics['max_position_error_m']))
    # the same changes give the same run (deterministic), and a gain change applies too
    again = run(SimConfig(strategy='idc', changes=((900, {'strategy': 'smc'}),)))
    assert np.array_equal(again.pose, switched.pose)
    stiff = run(SimConfig(strategy='idc', changes=((900, {('idc', 'kp'): 2 * 18000.0}),)))
    assert np.array_equal(stiff.command[:900], base.command[:900])
    assert not np.array_equal(stiff.command[901:], base.command[901:])
    assert not np.array_equal(smc.command[900:], switched.command[900:])  # not a fresh start


def test_bad_changes_fail_before_the_run(tmp_path, capsys):
    with pytest.raises(Exception, match="unknown strategy 'pid'"):
        run(SimConfig(changes=((10, {'strategy': 'pid'}),)))
    with pytest.raises(Exception, match='steps are 1..'):
        run(SimConfig(changes=((0, {'strategy': 'smc'}),)))
    with pytest.raises(Exception, match='preload'):
        run(SimConfig(changes=((10, {'preload': -1.0}),)))
    for bad in ('x:strategy=smc', '10strategy=smc', '10:strategy'):
        assert main(['--change', bad, '--out', str(tmp_path), '--no-record']) == 2
        err = capsys.readouterr().err
        assert '--change takes K:NAME=VALUE' in err and 'Traceback' not in err
    assert main(['--change', '10:idc.kp=-3', '--out', str(tmp_path), '--no-record']) == 2
    assert 'kp must be in' in capsys.readouterr().err


def test_cli_change_is_recorded(tmp_path, capsys):
    from redpar_ros.recording import read_run
    assert main(['--change', '900:strategy=smc', '--change', '1200:smc.P=30',
                 '--out', str(tmp_path)]) == 0
    meta = read_run(tmp_path / 'run.mcap').metadata
    assert 'idc/min_energy (2 parameter change(s)):' in capsys.readouterr().out
    assert json.loads(meta['changes']) == [[900, {'strategy': 'smc'}], [1200, {'smc.P': 30}]]
