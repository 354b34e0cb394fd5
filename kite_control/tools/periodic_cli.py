"""``kite-periodic``: solve the periodic OCP and write the orbit and its plot."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from kite_control.cli import OneLineParser, check_out_dir
from kite_control.solvers.periodic import solve_periodic
from kite_plant.params import TS_DEFAULT, SettingsError, check_int, check_real

REFERENCE_KN = 256.18


def main(argv: list[str] | None = None) -> None:
    ap = OneLineParser(
        prog='kite-periodic',
        description='Solve the periodic OCP (max average thrust, x(N_p) = x(0), h >= h_min) '
                    'and write OUT/periodic_orbit.json and OUT/periodic_orbit.png. '
                    f'Reference: {REFERENCE_KN} kN at 80 samples.')
    ap.add_argument('--samples', type=int, default=80,
                    help='orbit length N_p in samples (default 80)')
    ap.add_argument('--Ts', type=float, default=TS_DEFAULT,
                    help=f'sample time [s] (default {TS_DEFAULT:g})')
    ap.add_argument('--degree', type=int, default=3, help='Radau collocation degree (default 3)')
    ap.add_argument('--out', type=Path, default=Path('runs/periodic'), help='output folder')
    ap.add_argument('--json', action='store_true', help='print the result as JSON')
    args = ap.parse_args(argv)
    try:
        check_int('samples', args.samples, 4, 2000)
        check_int('degree', args.degree, 1, 9)
        check_real('Ts', args.Ts, 0.01, 10.0)
        check_out_dir('out', args.out)
    except SettingsError as err:
        print(f'kite-periodic: {err}', file=sys.stderr)
        sys.exit(2)
    orbit = solve_periodic(args.samples, Ts=args.Ts, degree=args.degree)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {'avg_thrust_kN': orbit.avg_thrust_kN, 'samples': orbit.samples,
              'Ts_s': orbit.Ts, 'status': orbit.status, 'iterations': orbit.iterations,
              'reference_kN': REFERENCE_KN,
              'deviation_percent': 100 * (orbit.avg_thrust_kN - REFERENCE_KN) / REFERENCE_KN}
    with open(args.out / 'periodic_orbit.json', 'w', encoding='utf-8') as f:
        json.dump({**result, 'theta_deg': np.degrees(orbit.x[:, 0]).tolist(),
                   'phi_deg': np.degrees(orbit.x[:, 1]).tolist(),
                   'psi_deg': np.degrees(orbit.x[:, 2]).tolist(), 'u': orbit.u.tolist()},
                  f, indent=2)
    from kite_control.analysis.figures import phi_theta_axes
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.5))
    phi_theta_axes(ax)
    ax.plot(np.degrees(orbit.x[:, 1]), np.degrees(orbit.x[:, 0]), 'o-', ms=3,
            label=f'periodic OCP, {orbit.samples} samples: {orbit.avg_thrust_kN:.2f} kN')
    ax.legend(loc='upper right', fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / 'periodic_orbit.png', dpi=120)
    plt.close(fig)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"periodic OCP, {orbit.samples} samples of {orbit.Ts} s: "
              f"{orbit.avg_thrust_kN:.3f} kN ({orbit.status}; reference {REFERENCE_KN} kN, "
              f"{result['deviation_percent']:+.3f} %) -> {args.out}")
    if not orbit.success:
        sys.exit(1)


if __name__ == '__main__':
    main()
