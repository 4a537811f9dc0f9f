"""Re-run the paper's Ziegler-Nichols PID tuning (Section 3.1) on a config's plant.

    python -m experiments.zn_tune configs/paper.toml [--set plant.ms=350] [--d 1e-4]

Prints the relay experiment's ultimate gain and period and the classic ZN gains, as a
`[[controllers]]` block to paste into a config.
"""

import argparse
import sys

from avss_jax.cli import UserError, read_config
from avss_jax.config import ConfigError, build
from avss_jax.studies.ziegler_nichols import relay_experiment, zn_gains


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--d", type=float, default=1e-4, help="relay amplitude (default 1e-4)")
    args = ap.parse_args(argv)
    try:
        scen = build(read_config(args.config, args.set))
        Ku, Pu = relay_experiment(scen.plant, d=args.d, Ts=scen.sim.Ts)
    except (ConfigError, UserError, ValueError) as e:
        print(f"zn_tune: error: {e}", file=sys.stderr)
        return 2
    g = zn_gains(Ku, Pu)
    print(f"# relay experiment: Ku = {Ku:.4g}, Pu = {Pu:.4g} s (classic ZN, quarter decay)")
    print('[[controllers]]\nname = "pid_zn"\nkind = "pid"')
    for k, v in g.items():
        print(f"{k} = {v:.4g}")
    print("direction = -1.0")
    return 0


if __name__ == "__main__":
    sys.exit(main())
