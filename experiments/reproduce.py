"""One command behind the README's result tables (issue 11).

    python -m experiments.reproduce --out results/reproduce [--only paper tune accuracy] [--update-readme]

Each section runs the project's own commands on the current code and renders a Markdown block;
`--update-readme` writes every block into README.md between its markers
`<!-- reproduce:NAME -->` and `<!-- /reproduce:NAME -->`, and `tests/test_reproduce.py` re-runs
the sections and checks that the README's blocks equal what they render. Sections:

- `tune`: `avss tune configs/tune_fbl.toml` and `configs/tune_fbl_robust.toml`, from the paper's
  poles (39): before/after on the exact plant, the validation ensemble, held-out worst-case J.
- `paper`: `avss run configs/paper.toml` (its `[ensemble]` of 8 members) with `fbl_tuned` set to
  the poles the `tune` section found (so the table is that of this code, not of a pasted result):
  Table 4 with each metric's [min, max] over the ensemble and the members meeting the
  requirements.
- `accuracy`: the closed loop's integration error. Each run's recorded inputs are replayed on
  the exact plant with SciPy's DOP853 (rtol 1e-13), restarted at every sample and at the bump's
  kinks; the block gives the largest travel difference at `sim.n_sub` = 1 and 2 (needs SciPy,
  in the `test` extra).

Figures, tables and JSON go to `--out`: `NAME.md` per section, `results.json`, and each command's
own output folder (`run_paper/`, `tune/`, `tune_robust/`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

import numpy as np

from avss_jax import cli

SECTIONS = ("tune", "paper", "accuracy")
README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")
CONFIGS = os.path.join(os.path.dirname(README), "configs")


def _g(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}g}"


def _poles(poles) -> str:
    out = []
    for p in poles:
        if isinstance(p, list):
            if p[1] < 0:
                continue  # the conjugate of the one before
            out.append(f"{p[0]:.3g} ± {p[1]:.2g}j" if p[1] > 1e-3 else f"{p[0]:.3g} (x2)")
        else:
            out.append(f"{p:.3g}")
    return ", ".join(out)


def _main(argv: list[str]) -> None:
    code = cli.main(argv)
    if code != 0:
        raise SystemExit(f"reproduce: `avss {' '.join(argv)}` exited {code}")


# -- sections ---------------------------------------------------------------------------------


def section_tune(out: str, results: dict) -> str:
    rows = []
    for label, cfg in (("nominal", "tune_fbl.toml"), ("robust", "tune_fbl_robust.toml")):
        d = os.path.join(out, "tune" if label == "nominal" else "tune_robust")
        _main(["tune", os.path.join(CONFIGS, cfg), "--out", d, "--quiet"])
        with open(os.path.join(d, "metrics.json")) as f:
            m = json.load(f)
        results[f"tune_{label}"] = m
        for when in ("before", "after"):
            s, v = m[when]["tuning"], m[when]["validation"]
            rows.append(
                f"| {label} | {when} | {_poles(m[when]['poles'])} | {m[when]['prefilter_pole']:.0f} "
                f"| {_g(s['J_worst'])} | {_g(s['rise_time_s_worst'])} | {_g(s['overshoot_pct_worst'])} "
                f"| {v['n_meet']}/{v['n']} | {_g(m[when]['holdout']['J_worst'])} |"
            )
        sel = m["selection"]
        rows.append(
            f"| {label} | selected | iteration {sel['iteration']} of {sel['iterations_run']} "
            f"(stopped: {sel['stopped']}) | | | | | | |"
        )
    nom = results["tune_nominal"]["after"]["holdout"]["J_worst"]
    rob = results["tune_robust"]["after"]["holdout"]["J_worst"]
    verdict = "beats" if rob < nom else "does **not** beat"
    lines = [
        "| run | | poles (rad/s) | prefilter | J (worst) | rise [s] | overshoot [%] "
        "| validation members meeting | held-out worst J |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"Robust tuning {verdict} nominal tuning on held-out worst-case J ({_g(rob, 4)} against "
        f"{_g(nom, 4)}).",
    ]
    return "\n".join(lines)


def section_paper(out: str, results: dict) -> str:
    argv = ["run", os.path.join(CONFIGS, "paper.toml"), "--out", os.path.join(out, "run_paper")]
    tuned = (results.get("tune_nominal") or {}).get("after")
    if tuned is not None:
        argv += [
            "--set",
            f"controllers.fbl_tuned.poles={json.dumps(tuned['poles'])}",
            "--set",
            f"controllers.fbl_tuned.prefilter_pole={tuned['prefilter_pole']!r}",
        ]
    _main(argv)
    d = os.path.join(out, "run_paper")
    with open(os.path.join(d, "table4.md")) as f:
        table = f.read()
    with open(os.path.join(d, "metrics.json")) as f:
        results["paper"] = json.load(f)
    body = table.split("\n", 2)[2].strip()  # drop the title line
    return body


def _rhs(p: dict, road: dict, u: float):
    """The exact plant of eqs (6)-(16) in NumPy (consistent sign, MODEL-NOTES 1), independent of
    the JAX code: spool command clipped at `x6_max`, the `sqrt|v|` damper, the orifice law."""
    ms, mu, A, Ps = p["ms"], p["mu"], p["A"], p["Ps"]
    cmd = min(max(p["Kv"] * u, -p["x6_max"]), p["x6_max"])

    def w(t):
        s = t - road["t_start"]
        if 0 <= s <= road["lam"] / road["V"]:
            return 0.5 * road["a"] * (1 - math.cos(2 * math.pi * road["V"] * s / road["lam"]))
        return 0.0

    def f(t, x):
        x1, x2, x3, x4, x5, x6 = x
        d, v = x2 - x1, x4 - x3
        spring = p["ks_lin"] * d + p["ks_nl"] * d**3
        damper = p["bs_lin"] * v - p["bs_sym"] * abs(v) + p["bs_nl"] * math.copysign(math.sqrt(abs(v)), v)
        act = A * x5
        z = Ps - np.sign(x6) * x5
        phi = math.copysign(math.sqrt(abs(z)), z)
        return [
            x3,
            x4,
            (spring + damper + act) / ms,
            (-spring - damper - act - p["kt"] * x2 + p["kt"] * w(t)) / mu,
            p["gamma"] * phi * x6 - p["beta"] * x5 - p["alpha"] * A * (x3 - x4),
            (cmd - x6) / p["tau"],
        ]

    return f


def replay_error(cfg: dict, t, x, u) -> float:
    """Largest |travel| difference between the run `(t, x, u)` and DOP853 (rtol 1e-13) on its
    recorded inputs from the same initial state (the input held over each sample; the solver
    restarted at every sample and at the bump's kinks, where the road's derivative jumps)."""
    from scipy.integrate import solve_ivp

    p, road = cfg["plant"], cfg["road"]
    Ts = cfg["sim"]["Ts"]
    kinks = [road["t_start"], road["t_start"] + road["lam"] / road["V"]]
    err = 0.0
    xk = np.asarray(x[0], dtype=float)
    for k in range(len(t) - 1):
        f = _rhs(p, road, float(u[k]))
        t0, t1 = float(t[k]), float(t[k]) + Ts
        cuts = [t0] + [c for c in kinks if t0 < c < t1] + [t1]
        for a, b in zip(cuts, cuts[1:]):
            xk = solve_ivp(f, (a, b), xk, method="DOP853", rtol=1e-13, atol=1e-16).y[:, -1]
        err = max(err, abs((xk[1] - xk[0]) - (x[k + 1][1] - x[k + 1][0])))
    return err


def section_accuracy(out: str, results: dict) -> str:
    from avss_jax.config import build

    lines = [
        "| controller | n_sub = 1 | n_sub = 2 |",
        "|---|---|---|",
    ]
    acc = {}
    for name in ("pid", "fbl_fast"):
        cells = []
        for n_sub in (1, 2):
            cfg = cli.read_config(os.path.join(CONFIGS, "paper.toml"), [f"sim.n_sub={n_sub}"])
            cfg["controllers"] = [c for c in cfg["controllers"] if c["name"] == name]
            scen = build(cfg)
            from avss_jax.experiment import evaluate_jit

            sol, _ = evaluate_jit(
                scen.plant, scen.road, scen.controllers[name], scen.reference, scen.sim, scen.metrics
            )
            e = replay_error(cfg, np.asarray(sol.t), np.asarray(sol.x), np.asarray(sol.u))
            acc[f"{name}.n_sub{n_sub}"] = e
            cells.append(f"{e:.2e} m")
        lines.append(f"| {name} | {' | '.join(cells)} |")
    results["accuracy"] = acc
    return "\n".join(lines)


RUNNERS = {"tune": section_tune, "paper": section_paper, "accuracy": section_accuracy}


def run(out: str, only=SECTIONS) -> dict[str, str]:
    """Run the sections (in the order of `SECTIONS`) and return `{name: markdown}`; writes
    `NAME.md` and `results.json` to `out`."""
    os.makedirs(out, exist_ok=True)
    results: dict = {}
    blocks = {}
    for name in SECTIONS:
        if name in only:
            print(f"[reproduce] {name} ...", file=sys.stderr, flush=True)
            blocks[name] = RUNNERS[name](out, results)
            with open(os.path.join(out, f"{name}.md"), "w") as f:
                f.write(blocks[name] + "\n")
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return blocks


def readme_blocks(text: str) -> dict[str, str]:
    """The README's generated blocks, `{name: markdown}`."""
    pat = re.compile(r"<!-- reproduce:(\w+) -->\n(?:(.*?)\n)?<!-- /reproduce:\1 -->", re.S)
    return {m.group(1): m.group(2) or "" for m in pat.finditer(text)}


def update_readme(blocks: dict[str, str], path: str = README) -> None:
    with open(path) as f:
        text = f.read()
    for name, body in blocks.items():
        start, end = f"<!-- reproduce:{name} -->", f"<!-- /reproduce:{name} -->"
        pat = re.compile(rf"{start}\n(?:.*?\n)?{end}", re.S)
        if not pat.search(text):
            raise SystemExit(f"reproduce: README.md has no block {start}")
        text = pat.sub(lambda m: f"{start}\n{body}\n{end}", text)
    with open(path, "w") as f:
        f.write(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/reproduce", help="output folder (default results/reproduce)")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--update-readme", action="store_true", help="write the blocks into README.md")
    args = ap.parse_args(argv)
    blocks = run(args.out, args.only)
    if args.update_readme:
        update_readme(blocks)
        print(f"[reproduce] updated {', '.join(blocks)} in {README}", file=sys.stderr)
    print(f"[reproduce] wrote {args.out}/ ({', '.join(f'{b}.md' for b in blocks)}, results.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
