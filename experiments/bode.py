"""Bode magnitudes of the sampled closed loop from road height to body acceleration, travel and
tyre load, from `avss_jax.sim.transmissibility` (autodiff linearisation at rest, exact
zero-order hold):

    python -m experiments.bode OUT [--config configs/sweep_road_class.toml] [--set k=v ...]

writes `OUT/bode_body_acc.png`, `OUT/bode_travel.png`, `OUT/bode_tyre_load.png` (one curve per
controller of the config whose sampled loop is stable at small signal; the body-acceleration
figure also shows the Wk-weighted response, dashed) and `OUT/bode.npz` (the complex responses).

The linearisation needs the smooth plant (the exact `sqrt|v|` damper has no slope at rest; see
the module docstring of `avss_jax.sim.transmissibility`), so the plant is run with
`PlantParams.smoothed()`'s scales unless `--set plant.eps_v=...` says otherwise; the design
model follows the plant where the config does not pin it. A controller whose sampled loop has an
eigenvalue on or outside the unit circle (PID limit-cycles on the valve rail; FBL of travel leaves
the bounce at |z| = 1.00002) has no steady sine response and is listed, not drawn.
"""

from __future__ import annotations

import argparse
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from avss_jax.cli import read_config  # noqa: E402
from avss_jax.config import build  # noqa: E402
from avss_jax.model.comfort import wk_response  # noqa: E402
from avss_jax.sim.transmissibility import OUTPUTS, transmissibility  # noqa: E402

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOOTH = ("plant.eps_v=1e-3", "plant.eps_x6=1e-6", "plant.eps_p=1e3")  # PlantParams.smoothed()
LABELS = {
    "body_acc": ("body acceleration / road height", "|a / w| [1/s^2]"),
    "travel": ("suspension travel / road height", "|y / w| [-]"),
    "tyre_load": ("dynamic tyre load / road height", "|F / w| [N/m]"),
}


def responses(config: str, sets=(), f=None):
    """`(f, {name: transmissibility}, {name: max |eig_z| of the excited modes}, Ts)` for every
    controller of `config`."""
    cfg = read_config(config, list(SMOOTH) + list(sets))
    scen = build(cfg)
    f = np.geomspace(0.3, 40.0, 240) if f is None else np.asarray(f, dtype=float)
    H, radius = {}, {}
    for name, c in scen.controllers.items():
        h = transmissibility(scen.plant, c, f, scen.sim.Ts)
        z = h["eig_z"]
        # drop the exact 1s: the controller's constants and counters (`init`'s matrices, guard
        # counts) ride in its flattened state and the passive strut's frozen x5; none is excited
        radius[name] = float(np.max(np.abs(z[np.abs(z - 1) > 1e-9])))
        H[name] = h
    return f, H, radius, scen.sim.Ts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="results folder (created)")
    p.add_argument("--config", default=os.path.join(HERE, "configs", "sweep_road_class.toml"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    f, H, radius, Ts = responses(args.config, args.set)
    stable = [n for n in H if radius[n] < 1.0]
    os.makedirs(args.out, exist_ok=True)
    wk = np.abs(wk_response(f, Ts))
    for k in OUTPUTS:
        title, ylabel = LABELS[k]
        fig, ax = plt.subplots(figsize=(6.5, 4.2))
        for name in stable:
            (line,) = ax.loglog(f, np.abs(H[name][k]), label=name)
            if k == "body_acc":
                ax.loglog(
                    f,
                    wk * np.abs(H[name][k]),
                    "--",
                    color=line.get_color(),
                    lw=0.9,
                    label=f"{name}, Wk-weighted",
                )
        ax.set(xlabel="frequency [Hz]", ylabel=ylabel, title=f"{title} (sampled loop, linearised at rest)")
        ax.grid(which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, f"bode_{k}.png"), dpi=110)
        plt.close(fig)
    np.savez(
        os.path.join(args.out, "bode.npz"),
        f=f,
        **{f"{n}.{k}": H[n][k] for n in H for k in OUTPUTS},
        **{f"{n}.eig_z": H[n]["eig_z"] for n in H},
    )
    print(
        "| controller | max abs(eig z) | drawn | peak abs(a/w) [1/s^2] at Hz | peak abs(F/w) [kN/m] at Hz |"
    )
    print("|---|---|---|---|---|")
    for name in H:
        a, t = np.abs(H[name]["body_acc"]), np.abs(H[name]["tyre_load"])
        if name in stable:
            ia, it = int(np.argmax(a)), int(np.argmax(t))
            peaks = f"{a[ia]:.4g} at {f[ia]:.3g} | {t[it] / 1e3:.4g} at {f[it]:.3g}"
        else:
            peaks = "no steady response | no steady response"
        print(f"| {name} | {radius[name]:.6g} | {'yes' if name in stable else 'no'} | {peaks} |")
    print(f"wrote {args.out}/ (bode_body_acc.png, bode_travel.png, bode_tyre_load.png, bode.npz)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
