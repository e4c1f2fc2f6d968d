"""
The results table of the README: every strategy, redundancy mode and condition.

``python -m redpar_ros.results`` (or ``make results``) runs the offline closed
loop (:func:`redpar_ros.sim.run`) on the default trajectory for each strategy
(gpc, idc, smc), each redundancy mode (min_energy, anti_backlash with a 1 N m
preload) and each condition:

* ``exact``: the controller's model is the plant, no noise;
* ``noise``: 1e-7 m of measurement noise at the arm tips (seed 0);
* ``mismatch``: a +20 % payload on the platform that the controller does not
  know;
* ``backlash`` (with ``--backlash``): 0.5 mrad of gear backlash in the plant.

It prints a markdown table (RMS and max position error, max psi error, effort,
sign changes) and writes the metrics of every run to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

from redpar_ros.controllers import CONTROLLERS
from redpar_ros.sim import run, SimConfig

__all__ = ['CONDITIONS', 'run_matrix', 'markdown_table', 'main']

CONDITIONS = {
    'exact': {},
    'noise': {'noise': 1e-7},
    'mismatch': {'mismatch': 0.2},
}
BACKLASH = {'backlash': {'backlash': 5e-4}}


def run_matrix(strategies=None, redundancies=('min_energy', 'anti_backlash'),
               conditions=None, progress=True):
    """Run every combination; returns a list of metrics dicts with ``condition``."""
    strategies = strategies or sorted(CONTROLLERS)
    conditions = conditions or CONDITIONS
    rows = []
    for cond, extra in conditions.items():
        for strategy in strategies:
            for red in redundancies:
                if progress:
                    print(f'  {strategy:4s} {red:14s} {cond} ...', file=sys.stderr, flush=True)
                m = run(SimConfig(strategy=strategy, redundancy=red, **extra)).metrics
                m['condition'] = cond
                rows.append(m)
    return rows


def markdown_table(rows):
    """Return the README's table of ``rows`` (metrics dicts with ``condition``)."""
    head = ('| strategy | redundancy | condition | RMS error [um] | max error [um] | '
            'max psi error [urad] | effort [N^2 m^2 s] | sign changes | saturated steps |')
    sep = '|' + '---|' * 9
    lines = [head, sep]
    for m in rows:
        lines.append(
            f"| {m['strategy']} | {m['redundancy']} | {m['condition']} | "
            f"{m['rms_position_error_m'] * 1e6:.3f} | {m['max_position_error_m'] * 1e6:.3f} | "
            f"{m['max_psi_error_rad'] * 1e6:.2f} | {m['torque_effort']:.3f} | "
            f"{sum(m['torque_sign_changes'])} | {m['saturated_steps']} |")
    return '\n'.join(lines)


def main(argv=None):
    """Entry point: run the matrix, print the table, write the JSON."""
    p = argparse.ArgumentParser(prog='python -m redpar_ros.results', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--strategy', action='append', choices=sorted(CONTROLLERS),
                   help='only this strategy (repeatable; default all)')
    p.add_argument('--backlash', action='store_true',
                   help='add the backlash condition (slow: the gear is stiff)')
    p.add_argument('--out', type=Path, default=Path('out/results.json'))
    args = p.parse_args(argv)
    conditions = dict(CONDITIONS)
    if args.backlash:
        conditions.update(BACKLASH)
    rows = run_matrix(args.strategy, conditions=conditions)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))
    print(markdown_table(rows))
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
