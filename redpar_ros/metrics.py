"""
Figures of merit of a run: tracking aberration, torques, effort.

Shared by ``redpar-sim`` and ``redpar-analyze`` so that both report the same
keys computed the same way.
"""

from __future__ import annotations

import numpy as np

__all__ = ['run_metrics', 'METRIC_KEYS']

METRIC_KEYS = ('strategy', 'redundancy', 'steps', 'rms_position_error_m',
               'max_position_error_m', 'rms_psi_error_rad', 'max_psi_error_rad',
               'max_abs_torque_nm', 'min_abs_torque_nm', 'torque_sign_changes',
               'torque_effort', 'step_time_us')


def sign_changes(u, eps=0.0):
    """
    Return the number of sign changes (4,) of each torque column of u (n, 4).

    A change is counted when the sign of consecutive nonzero samples differs;
    samples with |u| <= eps are skipped.
    """
    counts = []
    for col in np.asarray(u, float).T:
        s = np.sign(col[np.abs(col) > eps])
        counts.append(int(np.count_nonzero(s[1:] != s[:-1])) if len(s) > 1 else 0)
    return counts


def run_metrics(pose, pose_ref, torque, dt, strategy='', redundancy='', step_time_s=None):
    """
    Return the metrics of a run, with the keys of :data:`METRIC_KEYS`.

    Parameters
    ----------
    pose, pose_ref : (n, 3) array_like [m, m, rad]
        Actual and desired platform poses at the same sample times.
    torque : (n, 4) array_like [N m]
        Applied torques, held over each period.
    dt : float [s]
        Sampling period (for the effort integral).
    strategy, redundancy : str, optional
        Labels of the run, copied into the metrics' ``strategy`` and ``redundancy``.
    step_time_s : (n,) array_like [s], optional
        Controller compute time per step.

    """
    pose = np.asarray(pose, float)
    pose_ref = np.asarray(pose_ref, float)
    u = np.asarray(torque, float)
    err = np.hypot(pose[:, 0] - pose_ref[:, 0], pose[:, 1] - pose_ref[:, 1])
    epsi = np.abs(pose[:, 2] - pose_ref[:, 2])
    out = {
        'strategy': strategy,
        'redundancy': redundancy,
        'steps': int(len(pose)),
        'rms_position_error_m': float(np.sqrt(np.mean(err ** 2))),
        'max_position_error_m': float(np.max(err)),
        'rms_psi_error_rad': float(np.sqrt(np.mean(epsi ** 2))),
        'max_psi_error_rad': float(np.max(epsi)),
        'max_abs_torque_nm': float(np.max(np.abs(u))),
        'min_abs_torque_nm': [float(v) for v in np.min(np.abs(u), axis=0)],
        'torque_sign_changes': sign_changes(u),
        'torque_effort': float(np.sum(u ** 2) * dt),
    }
    if step_time_s is not None and len(step_time_s):
        st = np.asarray(step_time_s, float) * 1e6
        out['step_time_us'] = {'median': float(np.median(st)),
                               'p99': float(np.percentile(st, 99))}
    else:
        out['step_time_us'] = {'median': None, 'p99': None}
    return out
