"""One command behind the README's result tables (issue 11).

    python -m experiments.reproduce --out results/reproduce [--only paper tune accuracy] [--update-readme]

Each section runs the project's own commands on the current code and renders a Markdown block;
`--update-readme` writes every block into README.md between its markers
`<!-- reproduce:NAME -->` and `<!-- /reproduce:NAME -->`, and `tests/test_reproduce.py` re-runs
the sections and checks that the README's blocks equal what they render. Sections:

- `model`: MODEL-NOTES 1: the eigenvalues of the linearised plant with the actuator sign as
  printed and as used, and the open-loop (u = 0, valve closed) response to the eq (5) bump
  (`avss run configs/open_loop.toml`).
- `zn`: the Ziegler-Nichols relay experiment (`python -m experiments.zn_tune configs/paper.toml`).
- `identify`: `avss identify configs/identify.toml` and `configs/identify_rich.toml`, the NNIOL
  validation fits.
- `tune`: `avss tune configs/tune_fbl.toml` and `configs/tune_fbl_robust.toml`, from the paper's
  poles (39): before/after on the exact plant, the validation ensemble, held-out worst-case J.
- `starts`: `avss tune configs/tune_fbl.toml` again from the paper's poles moved by +-1e-9
  relative (another machine's rounding), next to the nominal start.
- `paper`: `avss run configs/paper.toml` (its `[ensemble]` of 8 members) with `fbl_tuned` set to
  the poles the `tune` section found (so the table is that of this code, not of a pasted result):
  Table 4 with each metric's [min, max] over the ensemble and the members meeting the
  requirements.
- `tail`: a larger ensemble (64 members, another seed) of the tuned and the hand-picked FBL on
  the eq (5) bump: how often a 1e-9 perturbation breaks the requirements.
- `accuracy`: the closed loop's integration error. Each run's recorded inputs are replayed on
  the exact plant with SciPy's DOP853 (rtol 1e-13), restarted at every sample and at the bump's
  kinks; the block gives the largest travel difference at `sim.n_sub` = 1 and 2 (needs SciPy,
  in the `test` extra).
- `sweep`: `avss sweep configs/sweep_speed_height.toml` (V x a, 8 x 8): per controller, the
  scenarios that meet the requirements and those that beat the Table 2 PID on J.
- `comfort`: `python -m experiments.comfort`: comfort and road holding of every controller as
  ratios to passive, on the bump and on ISO 8608 class C at 20 m/s, and the valve budget.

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

SECTIONS = ("model", "zn", "identify", "tune", "starts", "paper", "tail", "accuracy", "sweep", "comfort")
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


def section_model(out: str, results: dict) -> str:
    import jax
    import jax.numpy as jnp

    from avss_jax.params import PlantParams
    from avss_jax.plant import drift, linearise

    p = PlantParams(bs_nl=0.0, bs_sym=0.0)  # the linear spring and damper (plant.linearise)

    def printed(x, p):  # eqs (1)-(3) as printed: -A x5 on the body, +A x5 on the wheel
        act = p.A * x[4]
        return drift(x, p).at[2].add(-2 * act / p.ms).at[3].add(2 * act / p.mu)

    ev_printed = np.linalg.eigvals(np.asarray(jax.jacfwd(printed)(jnp.zeros(6), p)))
    ev = np.linalg.eigvals(np.asarray(linearise(p)))
    _main(["run", os.path.join(CONFIGS, "open_loop.toml"), "--out", os.path.join(out, "run_open_loop")])
    d = np.load(os.path.join(out, "run_open_loop", "trajectories.npz"))
    name = next(k[:-2] for k in d.files if k.endswith(".y"))
    y = np.abs(d[f"{name}.y"])
    k = int(np.argmax(y))
    results["model"] = {
        "printed_max_real": float(ev_printed.real.max()),
        "eigenvalues": [[float(e.real), float(e.imag)] for e in ev],
        "passive_peak_m": float(y[k]),
        "passive_peak_t": float(d["t"][k]),
    }

    def fmt(e):
        if abs(e.imag) < 1e-9:
            return f"{e.real:.3g}"
        return f"{e.real:.3g} {'+' if e.imag > 0 else '-'} {abs(e.imag):.4g}j"

    shown = sorted((e for e in ev if e.imag >= 0), key=lambda e: -abs(e))
    return "\n".join(
        [
            "| | value |",
            "|---|---|",
            f"| largest real part, sign as printed | +{ev_printed.real.max():.0f} rad/s (unstable) |",
            f"| eigenvalues, consistent sign (rad/s; pairs ±) | {', '.join(fmt(e) for e in shown)} |",
            "| open loop (u = 0, valve closed) under the eq (5) bump: peak travel "
            f"| {1e3 * y[k]:.3g} mm at t = {d['t'][k]:.3f} s |",
        ]
    )


def section_zn(out: str, results: dict) -> str:
    from avss_jax.config import build
    from avss_jax.ziegler_nichols import relay_experiment, zn_gains

    scen = build(cli.read_config(os.path.join(CONFIGS, "paper.toml"), ["ensemble.n=0"]))
    Ku, Pu = relay_experiment(scen.plant, d=1e-4, Ts=scen.sim.Ts)
    g = zn_gains(Ku, Pu)
    results["zn"] = {"Ku": Ku, "Pu": Pu, **g}
    return (
        f"A relay experiment gives Ku = {Ku:.4g} and Pu = {Pu:.3g} s, and the classic quarter-decay "
        f"rule gives Kp = {g['Kp']:.3g}, Ti = {g['Ti']:.3g} s, Td = {g['Td']:.2g} s (`pid_zn` in the "
        "paper config)."
    )


def section_identify(out: str, results: dict) -> str:
    rows = []
    for label, cfg in (("Table 3 as printed", "identify.toml"), ("rich", "identify_rich.toml")):
        d = os.path.join(out, "identify_" + cfg.split(".")[0])
        _main(["identify", os.path.join(CONFIGS, cfg), "--out", d])
        with open(os.path.join(d, "identification.json")) as f:
            m = json.load(f)
        results[f"identify_{cfg.split('.')[0]}"] = m
        s, v = m["structure"], m["validation"]
        rows.append(
            f"| {label} (`configs/{cfg}`, {1e3 * m['Ts_model']:.3g} ms, lags {s['n_af']}/{s['n_bf']}/"
            f"{s['n_ag']}/{s['n_bg']}, {s['hidden_f']}/{s['hidden_g']} units) "
            f"| {100 * v['fit_one_step']:.4g} % | {100 * v['fit_increment']:.3g} % "
            f"| {100 * v['fit_free_run']:.2g} % | {100 * v['frac_outside_ee']:.0f} % / "
            f"{100 * v['frac_outside_ue']:.0f} % |"
        )
    return "\n".join(
        [
            "| model | one-step y | one-step increment | free run "
            "| residual lags outside the 95 % band (auto / cross) |",
            "|---|---|---|---|---|",
            *rows,
        ]
    )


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


START_RELS = (1e-9, -1e-9)


def section_starts(out: str, results: dict) -> str:
    with open(os.path.join(CONFIGS, "tune_fbl.toml"), "rb") as f:
        import tomllib

        poles = next(c["poles"] for c in tomllib.load(f)["controllers"] if c["name"] == "fbl")
    lines = [
        "| start | poles (rad/s) | J | rise [s] | overshoot [%] | validation runs meeting | selected |",
        "|---|---|---|---|---|---|---|",
    ]
    runs = [("paper's (39)", results["tune_nominal"])]
    for k, rel in enumerate(START_RELS):
        moved = [[re * (1 + rel), im * (1 + rel)] for re, im in poles]
        d = os.path.join(out, f"tune_start{k}")
        _main(
            ["tune", os.path.join(CONFIGS, "tune_fbl.toml"), "--out", d, "--quiet"]
            + ["--set", f"controllers.fbl.poles={json.dumps(moved)}"]
        )
        with open(os.path.join(d, "metrics.json")) as f:
            m = json.load(f)
        results[f"tune_start{k}"] = m
        runs.append((f"x (1 {'+' if rel > 0 else '-'} 1e-9)", m))
    for label, m in runs:
        a, v, sel = m["after"], m["after"]["validation"], m["selection"]
        s = a["tuning"]
        lines.append(
            f"| {label} | {_poles(a['poles'])} | {_g(s['J_worst'])} | {_g(s['rise_time_s_worst'])} "
            f"| {_g(s['overshoot_pct_worst'])} | {v['n_meet']}/{v['n']} "
            f"| iteration {sel['iteration']}{' (meets the targets)' if v['feasible'] else ''} |"
        )
    return "\n".join(lines)


def section_tail(out: str, results: dict) -> str:
    import jax.numpy as jnp

    from avss_jax.config import build
    from avss_jax.ensemble import evaluate_members, perturb, spread

    sets = ["ensemble.n=0"]
    tuned = (results.get("tune_nominal") or {}).get("after")
    if tuned is not None:
        sets += [f"controllers.fbl_tuned.poles={json.dumps(tuned['poles'])}"]
    scen = build(cli.read_config(os.path.join(CONFIGS, "paper.toml"), sets))
    plants, x0 = perturb(scen.plant, 64, 1e-9, seed=7)
    lines = [
        "| controller | members meeting (of 64) | rise [s] | overshoot [%]: median, max |",
        "|---|---|---|---|",
    ]
    tail = {}
    for name in ("fbl_tuned", "fbl_fast"):
        m = evaluate_members(
            plants, jnp.asarray(x0), scen.road, scen.controllers[name], scen.reference, scen.sim, scen.metrics
        )
        e = spread(m, True)
        tail[name] = e
        r, o = e["rise_time_s"], e["overshoot_pct"]
        lines.append(
            f"| {name} | {e['n_meet']} | {_g(r['min'])}-{_g(r['max'])} | {_g(o['median'])}, {_g(o['max'])} |"
        )
    results["tail"] = tail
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


def section_sweep(out: str, results: dict) -> str:
    import csv

    d = os.path.join(out, "sweep_speed_height")
    _main(["sweep", os.path.join(CONFIGS, "sweep_speed_height.toml"), "--out", d, "--no-figures"])
    with open(os.path.join(d, "sweep.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    names = list(dict.fromkeys(r["controller"] for r in rows))
    by = {n: {r["scenario"]: r for r in rows if r["controller"] == n} for n in names}
    pid = by.get("pid")
    n_scen = len(by[names[0]])
    J = lambda r: float(r["J"]) if r["J"] not in ("", "nan") else math.inf  # noqa: E731
    counts = {}
    lines = [
        "| controller | meets rise & overshoot | beats PID on J | median J |",
        "|---|---|---|---|",
    ]
    for n in names:
        rs = by[n]
        meets = sum(r["meets_requirements"] in ("True", "true", "1") for r in rs.values())
        beats = None if pid is None or n == "pid" else sum(J(r) < J(pid[k]) for k, r in rs.items())
        med = float(np.median([J(r) for r in rs.values()]))
        counts[n] = {"meets": meets, "beats_pid": beats, "median_J": med, "n": n_scen}
        lines.append(
            f"| {n} | {meets} of {n_scen} | {'' if beats is None else f'{beats} of {n_scen}'} | {med:.3g} |"
        )
    results["sweep_speed_height"] = counts
    return "\n".join(lines)


def section_comfort(out: str, results: dict) -> str:
    from experiments import comfort

    return comfort.markdown().strip()


RUNNERS = {
    "model": section_model,
    "zn": section_zn,
    "identify": section_identify,
    "tune": section_tune,
    "starts": section_starts,
    "tail": section_tail,
    "paper": section_paper,
    "accuracy": section_accuracy,
    "sweep": section_sweep,
    "comfort": section_comfort,
}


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
