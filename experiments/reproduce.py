"""One command behind the published result tables of the README and the docs.

    python -m experiments.reproduce --out results/reproduce [--only paper tune accuracy] [--update-readme]

Each section runs the project's own commands on the current code and renders a Markdown block;
`--update-readme` writes every block between its markers `<!-- reproduce:NAME -->` and
`<!-- /reproduce:NAME -->`, in README.md or the docs page that holds it
(`experiments/published.py`), and `tests/test_reproduce.py` re-runs the sections and checks that
each published block agrees with what they render, under the section's entry in `POLICIES`:
exact to the printed digit for contracting loops, verdicts and spreads for chaotic ones.
Sections:

- `model`: the eigenvalues of the linearised plant with the actuator sign as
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
- `nntune`: `avss tune configs/tune_nnfbl_2dof.toml`, closed-loop training of the NN-FBL in the
  settling loop: weights and gains, gains alone on the identified network, and the NN-Lie law
  with both networks (`Lf^4 h` too).
- `tunerandom`: `python -m experiments.tune_vs_random`: `avss tune configs/tune_fbl_2dof.toml`
  against random search with the same budget and validation in the tuner's neighbourhood.
- `bound`: `avss bound`, the optimal-control bound: the lowest J of eq (17) that any input of this
  actuator reaches on the paper scenario, and the lowest a_w on ISO 8608 classes A-D at 10, 20
  and 30 m/s (`configs/bound_comfort.toml`), beside the comfort law and the best travel tracker.
- `comfortlaw`: `avss tune configs/tune_preview.toml`, the comfort law with road preview tuned
  for the ride, and the tuned law on each class at 20 m/s against the passive car.
- `tyre`: the paper run and the comfort law with the linear and with the unilateral tyre.
- `sweep`: `avss sweep configs/sweep_speed_height.toml` (V x a, 8 x 8): per controller, the
  scenarios that meet the requirements and those that beat the Table 2 PID on J.
- `comfort`: `python -m experiments.comfort`: comfort and road holding of every controller as
  ratios to passive, on the bump and on ISO 8608 class C at 20 m/s, and the valve budget.

Figures, tables and JSON go to `--out`: `NAME.md` per section, `results.json`, and each command's
own output folder (`run_paper/`, `tune/`, `tune_robust/`).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import re
import shutil
import sys

import numpy as np

from experiments import published


class _Cli:
    """`avss_jax.cli`, imported on first use: the sections rendered from committed files
    (`FILE_SECTIONS`) and the block helpers (`experiments/published.py`) need neither JAX nor the
    package."""

    def __getattr__(self, name):
        from avss_jax import cli as _cli

        return getattr(_cli, name)


cli = _Cli()

SECTIONS = (
    "model",
    "zeros",
    "zn",
    "identify",
    "tune",
    "starts",
    "paper",
    "nnfbl",
    "nncontrol",
    "nntune",
    "tail",
    "accuracy",
    "sweep",
    "comfort",
    "roadclass",
    "skytune",
    "tunerandom",
    "bound",
    "comfortlaw",
    "tyre",
    "bode",
    "perf",
    "headline",
    "sweepbench",
)
# rendered from committed files only (machine-dependent timings, not re-measured): cheap
FILE_SECTIONS = ("perf", "headline", "sweepbench")
ROOT = published.ROOT
CONFIGS = os.path.join(ROOT, "configs")
BENCH_RESULTS = os.path.join(ROOT, "benchmarks", "results.json")
BENCH_SWEEP = os.path.join(ROOT, "benchmarks", "sweep_full.json")
# Figures published with a section's block by `--update-readme`: (from --out, to the repository)
FIGURES = {
    "paper": (("run_paper/figures/travel_fbl_2dof.png", "docs/img/travel_fbl_2dof.png"),),
    "bound": (
        ("bound/roadclass.png", "docs/img/bound_roadclass.png"),
        ("bound/C20/figures/loss.png", "docs/img/bound_loss.png"),
    ),
    "comfortlaw": (("tune_preview/figures/loss.png", "docs/img/preview_loss.png"),),
    "nntune": (
        ("tune_nn/figures/loss.png", "docs/img/nntune_loss.png"),
        ("tune_nn/figures/travel_before_after.png", "docs/img/nntune_travel.png"),
    ),
}
# How a fresh run is compared with each published block (`experiments/published.py`); a section
# not named here is exact. Chaotic: the travel-only FBLs (`fbl_fast`, `fbl_tuned`, the `fbl` of the
# sweep), NN predictive control and the continuous NN-FBL, which a 1e-14 change of the plant moves
# by millimetres after the bump (the `tail` block), and `nnfbl_2dof`, whose loop contracts under a
# change of the plant but from exact rest keeps ~1e-5 m of a 1e-13 m initial difference (the exact
# damper's infinite slope at rest: docs/controllers.md#nnfbl_2dof), so that its last digits follow
# the rounding; free: the poles at which a tuner on such a loop stops, and its iteration count.
# The contracting loops (PID, `fbl_paper`, `fbl_2dof`, the discrete NNFBLs, the open loop) are exact.
_CHAOTIC_CONTROLLERS = ("fbl_fast", "fbl_tuned", "npc", "nnfbl_lie", "nnfbl_2dof")
POLICIES: dict[str, published.Policy] = {
    "paper": published.Policy(chaotic=(*_CHAOTIC_CONTROLLERS, "re:^Nominal runs")),
    # the 1e-14 column is rounding (contracting) or chaos; the cost is this machine's timing
    "nncontrol": published.Policy(
        chaotic=(r"re:^\| `(npc|nnfbl_lie|fbl_tuned|nnfbl_2dof)`", r"re:^`npc`'s J"),
        free=("1e-14 of ms moves y by [m]", "ms per trajectory"),
    ),
    "tail": published.Policy(chaotic=("fbl_tuned", "fbl_fast", "re:^Chaos")),
    "sweep": published.Policy(chaotic=("fbl", "npc", "nnfbl_2dof")),
    # which iterates are feasible sits near the settling and overshoot bounds (neighbouring
    # iterates settle within 0.6 mm and beyond 5 mm), and the NN-Lie loop fails at the bump: the
    # selection's numbers and that row are draws of the rounding; test_reproduce asserts the claims
    "nntune": published.Policy(
        chaotic=(r"re:^\| F~",),
        free=(
            "selected (validated: targets and settling)",
            "J (mean)",
            "rise [s]",
            "overshoot [%]",
            "settling [mm]",
            "G~ fit (1 - NRMSE)",
        ),
    ),
    "tune": published.Policy(
        chaotic=(r"re:^\| \w+ \| (after|selected) \|", "re:^Robust tuning"),
        free=("poles (rad/s)", "validation members meeting"),
    ),
    "starts": published.Policy(chaotic=("re:.",), free=("poles (rad/s)", "validation runs meeting")),
    # the tuner's selection and the random searches' feasibility sit within rounding of the
    # overshoot limit, so which iterate is selected, and which seeds find a feasible one, is a draw
    "tunerandom": published.Policy(chaotic=("re:.",), free=("result: validated mean J",)),
    "roadclass": published.Policy(chaotic=("fbl", "fbl_sky")),
    # a descent of 150 L-BFGS steps through a non-convex problem: its path, and so its digits,
    # follow the rounding; the claims (below every controller, the plateau) are asserted on
    # results.json by tests/test_reproduce.py
    "bound": published.Policy(chaotic=("re:.",)),
    # the comfort law's loop contracts (its 1e-14 column is rounding), but its tuning starts from the
    # bound's descent, whose path follows the rounding (the `bound` block): the tuning line is a draw
    "comfortlaw": published.Policy(
        chaotic=("re:^`avss tune configs/tune_preview.toml`",), free=("1e-14 of ms moves y by [m]",)
    ),
    "tyre": published.Policy(chaotic=_CHAOTIC_CONTROLLERS),
    "comfort": published.Policy(chaotic=(r"re:^\| [^|]+ \| (fbl_fast|fbl_tuned) \|", "re:^Active entries")),
}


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

    from avss_jax.model.params import PlantParams
    from avss_jax.model.plant import drift, linearise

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
            *_valve_open_rows(results),
        ]
    )


ZERO_TS = (1e-3, 2e-3, 5e-3, 10e-3, 20e-3)


def section_zeros(out: str, results: dict) -> str:
    """The zeros from the spool command `u` to the travel of the linearised plant (linear spring
    and damper, consistent sign): in continuous time (the zero dynamics of FBL on travel) and
    discretised with zero-order hold at the model sample times an NNIOL model could use."""
    import warnings

    from scipy.signal import cont2discrete, ss2zpk

    from avss_jax.model.params import PlantParams
    from avss_jax.model.plant import linearise

    p = PlantParams(bs_nl=0.0, bs_sym=0.0)
    A = np.asarray(linearise(p))
    B = np.zeros((6, 1))
    B[5, 0] = float(p.Kv) / float(p.tau)
    C = np.array([[-1.0, 1.0, 0.0, 0.0, 0.0, 0.0]])  # y = x2 - x1
    D = np.zeros((1, 1))

    def zpk(*sys):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # BadCoefficients: the ZOH numerator's tiny leading terms
            z, pl, _ = ss2zpk(*sys)
        return z[np.isfinite(z)], pl

    def fmt(zs, digits=3):
        out = []
        for e in sorted(zs, key=lambda e: (-abs(e), e.real, -e.imag)):
            if abs(e.imag) < 1e-9:
                out.append(f"{e.real:.{digits}g}")
            elif e.imag > 0 and abs(e.real) < 1e-9 * abs(e):
                out.append(f"± {e.imag:.{digits}g}j")
            elif e.imag > 0:
                out.append(f"{e.real:.{digits}g} ± {e.imag:.{digits}g}j")
        return ", ".join(out)

    zc, _ = zpk(A, B, C, D)
    zc = zc[np.abs(zc) < 1e4]  # relative degree 4: 2 finite zeros; the rest are numerical infinities
    bounce = max(zc, key=lambda e: e.imag)
    wn = abs(bounce)
    lines = [
        "| model | zeros of u → travel | largest abs(zero) |",
        "|---|---|---|",
        f"| continuous (the zero dynamics, rad/s) | {fmt(zc, 4)} | |",
    ]
    res = {"continuous": [[float(e.real), float(e.imag)] for e in zc]}
    for Ts in ZERO_TS:
        Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, C, D), Ts, "zoh")
        z, pl = zpk(Ad, Bd, Cd, Dd)
        res[f"{Ts:g}"] = [[float(e.real), float(e.imag)] for e in z]
        lines.append(f"| ZOH, Ts = {1e3 * Ts:g} ms | {fmt(z, 3)} | {np.max(np.abs(z)):.3f} |")
    lines += [
        "",
        f"The continuous pair is the whole car bouncing on the tyre: {wn / (2 * np.pi):.2g} Hz "
        f"({wn:.4g} rad/s; sqrt(kt / (ms + mu)) = {np.sqrt(float(p.kt) / float(p.ms + p.mu)):.4g} rad/s), "
        + (
            f"damping ratio {-bounce.real / wn:.2g}."
            if abs(bounce.real) >= 1e-6 * wn
            else "undamped (damping ratio below 1e-6 in magnitude)."
        ),
    ]
    results["zeros"] = res
    return "\n".join(lines)


def _valve_open_rows(results: dict) -> list[str]:
    """10-90 % times of a travel change with the valve held fully open from rest on a flat road
    (SciPy DOP853 on the NumPy plant `_rhs`, Table 1, `configs/open_loop.toml`'s valve): the
    fastest step any controller of this actuator can track."""
    from scipy.integrate import solve_ivp

    cfg = cli.read_config(os.path.join(CONFIGS, "open_loop.toml"))
    p, road = cfg["plant"], dict(cfg["road"], a=0.0)
    t = np.arange(0.0, 1.0, 1e-5)
    rows, res = [], {}
    for d in (0.02, 0.04):
        cells = []
        for sign in (1, -1):  # y up: u = -u_max (a positive u extends the strut)
            f = _rhs(p, road, -sign * p["u_max"])
            sol = solve_ivp(
                f, (0.0, 1.0), np.zeros(6), method="DOP853", rtol=1e-10, atol=1e-14, dense_output=True
            )
            x = sol.sol(t)
            y = sign * (x[1] - x[0])
            rise = float(t[np.argmax(y >= 0.9 * d)] - t[np.argmax(y >= 0.1 * d)])
            res[f"{'+' if sign > 0 else '-'}{d:g}"] = rise
            cells.append(f"{'+' if sign > 0 else '-'}{100 * d:g} cm: {rise:.3g} s")
        rows.append(
            f"| valve held fully open from rest (flat road): 10-90 % of a {100 * d:g} cm travel change "
            f"| {', '.join(cells)} |"
        )
    results["valve_open_rise_s"] = res
    return rows


def section_zn(out: str, results: dict) -> str:
    from avss_jax.config import build
    from avss_jax.studies.ziegler_nichols import relay_experiment, zn_gains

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
    from avss_jax.sim.ensemble import evaluate_members, perturb, spread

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
    for name in ("fbl_tuned", "fbl_fast", "fbl_2dof"):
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
    from avss_jax.model.plant import travel
    from avss_jax.sim.experiment import evaluate_jit

    chaos = {}
    ms = float(cli.read_config(os.path.join(CONFIGS, "paper.toml"), sets)["plant"]["ms"])
    for name in ("fbl_tuned", "fbl_fast", "fbl_2dof"):
        ys = []
        for rel in (0.0, 1e-14):
            cfg = cli.read_config(
                os.path.join(CONFIGS, "paper.toml"), sets + [f"plant.ms={ms * (1 + rel)!r}"]
            )
            sc = build(cfg)
            sol, _ = evaluate_jit(sc.plant, sc.road, sc.controllers[name], sc.reference, sc.sim, sc.metrics)
            ys.append(np.asarray(travel(sol.x)))
        chaos[name] = float(np.max(np.abs(ys[1] - ys[0])))
    results["chaos_dy_m"] = chaos
    lines += [
        "",
        f"Chaos: `plant.ms` ({ms:g} kg) moved by 1e-14 relative moves the travel by up to "
        + ", ".join(f"{1e3 * v:.2g} mm ({n})" for n, v in chaos.items())
        + ".",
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
    m = results["paper"]
    Ts = _paper_Ts()
    failed = [f"{n} {r['status']} at {r['k_fail'] * Ts:.2f} s" for n, r in m.items() if r["status"] != "ok"]
    sat = [f"{n} {r['n_saturated']:.0f} of {r['k_fail']}" for n, r in m.items()]
    return (
        body
        + "\nNominal runs: "
        + ("failed: " + ", ".join(failed) + "; " if failed else "")
        + "samples with u saturated, of those before any failure: "
        + ", ".join(sat)
        + "."
    )


def _rhs(p: dict, road: dict, u: float):
    """The exact plant of eqs (6)-(16) in NumPy (the consistent actuator sign of docs/model.md),
    independent of the JAX code: spool command clipped at `x6_max`, the `sqrt|v|` damper, the
    orifice law."""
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


def _replay_at(config: str, n_sub: int, name: str | None = None) -> float:
    """`replay_error` of one controller of `configs/CONFIG` (its first if `name` is None) at
    `sim.n_sub` = `n_sub`."""
    from avss_jax.config import build
    from avss_jax.sim.experiment import evaluate_jit

    cfg = cli.read_config(os.path.join(CONFIGS, config), [f"sim.n_sub={n_sub}"])
    if name is not None:
        cfg["controllers"] = [c for c in cfg["controllers"] if c["name"] == name]
    scen = build(cfg)
    ctrl = next(iter(scen.controllers.values()))
    sol, _ = evaluate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim, scen.metrics)
    return replay_error(cfg, np.asarray(sol.t), np.asarray(sol.x), np.asarray(sol.u))


def section_accuracy(out: str, results: dict) -> str:
    lines = [
        "| controller | n_sub = 1 | n_sub = 2 |",
        "|---|---|---|",
    ]
    acc = {}
    for name in ("pid", "fbl_fast"):
        errs = [_replay_at("paper.toml", n_sub, name) for n_sub in (1, 2)]
        acc.update({f"{name}.n_sub{n}": e for n, e in zip((1, 2), errs)})
        lines.append(f"| {name} | {' | '.join(f'{e:.2e} m' for e in errs)} |")
    results["accuracy"] = acc
    # the passive plant (u = 0, valve closed) under the bump: configs/open_loop.toml
    errs = [_replay_at("open_loop.toml", n_sub) for n_sub in (1, 2)]
    cells = " | ".join(f"{e:.2e} m" for e in errs)
    lines.append(f"| open loop (`configs/open_loop.toml`, u = 0) | {cells} |")
    results["accuracy_open_loop"] = {f"n_sub{n}": e for n, e in zip((1, 2), errs)}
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
    # by speed: meets / beats PID, per controller (the heights of each speed together)
    speeds = sorted({float(r["road.V"]) for r in by[names[0]].values()}) if "road.V" in rows[0] else []
    if speeds:
        lines += [
            "",
            "By speed (of the bump heights at each speed): meets the requirements / beats PID on J",
            "",
            "| V [m/s] | " + " | ".join(names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for V in speeds:
            cells = []
            for n in names:
                rs = {k: r for k, r in by[n].items() if float(r["road.V"]) == V}
                meets = sum(r["meets_requirements"] in ("True", "true", "1") for r in rs.values())
                beats = (
                    "" if pid is None or n == "pid" else f" / {sum(J(r) < J(pid[k]) for k, r in rs.items())}"
                )
                cells.append(f"{meets}{beats} of {len(rs)}")
            lines.append(f"| {V:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def section_comfort(out: str, results: dict) -> str:
    from experiments import comfort

    return comfort.markdown().strip()


def _paper_metrics(out: str, results: dict) -> dict:
    """The paper run's metrics.json: of this reproduce run, or run here (`--only nncontrol`)."""
    if "paper" not in results:
        path = os.path.join(out, "run_paper", "metrics.json")
        if not os.path.exists(path):
            section_paper(out, results)
        else:
            with open(path) as f:
                results["paper"] = json.load(f)
    return results["paper"]


def _paper_Ts() -> float:
    import tomllib

    with open(os.path.join(CONFIGS, "paper.toml"), "rb") as f:
        return float(tomllib.load(f).get("sim", {}).get("Ts", 1e-3))


def section_nnfbl(out: str, results: dict) -> str:
    """The paper run's NNFBL columns: the Table 3 model and the rich one."""
    import tomllib

    m = _paper_metrics(out, results)
    with open(os.path.join(CONFIGS, "paper.toml"), "rb") as f:
        ctrl = {c["name"]: c for c in tomllib.load(f)["controllers"]}
    lines = ["| | J | rise | overshoot | status |", "|---|---|---|---|---|"]
    for name, label in (("nnfbl", "Table 3 structure"), ("nnfbl_rich", "rich 20 ms model")):
        r = m[name]
        poles = ", ".join(f"{p:g}" for p in ctrl[name]["poles"])
        J = f"{r['J']:.4g}"
        if r.get("J_partial"):
            J += f" (partial, to {r['k_fail'] * _paper_Ts():.2f} s)"
        lines.append(
            f"| `{name}` ({label}, poles {poles} rad/s) | {J} | {_g(r['rise_time_s'])} s "
            f"| {_g(r['overshoot_pct'])} % | {r['status']} |"
        )
    return "\n".join(lines)


def section_nncontrol(out: str, results: dict) -> str:
    """The NN controllers of the paper run (its 8-member ensemble) beside the exact ones, with
    the settling metric, what a 1e-14 change of `plant.ms` does to the travel and the cost of one
    trajectory (median of 3 compiled runs); a 32-member ensemble of `npc` (seed 0), the Lie
    networks' held-out fit (`models/lie/model.json`) and where `nnfbl_lie` fails."""
    import time

    import jax
    import jax.numpy as jnp

    from avss_jax.config import build
    from avss_jax.model.plant import travel
    from avss_jax.sim.ensemble import evaluate_members, perturb, spread
    from avss_jax.sim.experiment import evaluate_jit

    m = _paper_metrics(out, results)
    paper = os.path.join(CONFIGS, "paper.toml")
    scen = build(cli.read_config(paper, ["ensemble.n=0"]))
    plants, x0 = perturb(scen.plant, 32, 1e-9, seed=0)
    mem = evaluate_members(
        plants, jnp.asarray(x0), scen.road, scen.controllers["npc"], scen.reference, scen.sim, scen.metrics
    )
    e32 = spread(mem, bool(m["npc"]["meets_requirements"]))
    ms = float(cli.read_config(paper, ["ensemble.n=0"])["plant"]["ms"])
    moved = build(cli.read_config(paper, ["ensemble.n=0", f"plant.ms={ms * (1 + 1e-14)!r}"]))

    def measure(name):
        """(max |dy| under the 1e-14 change, seconds per trajectory)."""
        ys, times = [], []
        for sc in (scen, moved):
            args = (sc.plant, sc.road, sc.controllers[name], sc.reference, sc.sim, sc.metrics)
            sol, _ = evaluate_jit(*args)
            ys.append(np.asarray(travel(sol.x)))
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(evaluate_jit(*args))
            times.append(time.perf_counter() - t0)
        return float(np.max(np.abs(ys[1] - ys[0]))), float(np.median(times))

    def row(name, label, extra=""):
        r = m[name]
        e = r["ensemble"]
        dy, cost = measure(name)
        chaos[name] = dy
        J = f"{r['J']:.4g}" + (" (partial)" if r.get("J_partial") else "")
        rise = "n/a" if r["rise_time_s"] is None else f"{_g(r['rise_time_s'])} s"
        ov = "n/a" if r["overshoot_pct"] is None else f"{r['overshoot_pct']:.3g} %"
        settle = "n/a" if r.get("settle_dev") is None else f"{1e3 * r['settle_dev']:.3g}"
        return (
            f"| {label} | {J} | {rise} | {ov} | {settle} | {r['status']} | {e['n_meet']}/{e['n']}{extra} "
            f"| {dy:.2g} | {1e3 * cost:.3g} |"
        )

    fit = {}
    with open(os.path.join(ROOT, "models", "lie", "model.json")) as f:
        fit = json.load(f)["config"]["held_out_fit"]
    lie = m["nnfbl_lie"]
    Ts = _paper_Ts()
    o32 = e32["overshoot_pct"]["max"]
    chaos: dict = {}
    lines = [
        "| | J | rise | overshoot | settling [mm] | status | ensemble: members meeting "
        "| 1e-14 of ms moves y by [m] | ms per trajectory |",
        "|---|---|---|---|---|---|---|---|---|",
        row(
            "nnfbl_2dof",
            "`nnfbl_2dof` (NN-FBL, settling loop; `G~` of `models/lie_2dof`, trained in the loop)",
        ),
        row(
            "npc",
            "`npc` (NN predictive control, `models/rich`, 20 ms)",
            f" ({e32['n_meet']}/{e32['n']} at seed 0; overshoot at most {_g(o32, 2)} %)",
        ),
        row("nnfbl_lie", "`nnfbl_lie` (NN-FBL of the continuous plant, `models/lie`)"),
        row("fbl_2dof", "`fbl_2dof` (exact FBL, settling loop), for reference"),
        row("fbl_tuned", "`fbl_tuned` (exact FBL, tuned poles), for reference"),
        row("pid", "`pid` (Table 2), for reference"),
        "",
        f"`npc`'s J is {m['npc']['J'] / m['pid']['J']:.2f} of the Table 2 PID's, `nnfbl_2dof`'s "
        f"{m['nnfbl_2dof']['J'] / m['pid']['J']:.2f}. Settling: max abs(y - r) from 1 s after the bump "
        "to the next step (<= 1 mm asked). Lie networks on held-out "
        f"states (`models/lie/model.json`): `Lg Lf^3 h` 1 - NRMSE = {100 * fit['g_fit']:.0f} %, median "
        f"relative error {100 * fit['g_median_rel']:.2g} %; `Lf^4 h` 1 - NRMSE = {100 * fit['f_fit']:.0f} %. "
        f"`nnfbl_lie` is saturated in {lie['n_saturated']:.0f} of the {lie['k_fail']} samples before its "
        f"failure ({lie['status']} at {lie['k_fail'] * Ts:.2f} s).",
    ]
    results["nncontrol"] = {"npc_ensemble32": e32, "chaos_dy_m": chaos}
    return "\n".join(lines)


# (label, train, extra --set) of the `nntune` runs: the committed result, its gains alone, the
# NN-Lie law with both networks (10 iterations: its loop never leaves the travel limit)
NNTUNE_RUNS = (
    ("tune_nn", "weights of G~ and gains", ()),
    ("tune_nn_gains", "gains only (identified G~)", ("tune.train=[]",)),
    (
        "tune_nn_fg",
        "F~, G~ and gains (NN-Lie law)",
        ('controllers.nnfbl_2dof.networks=["f","g"]', 'tune.train=["f","g"]', "tune.iterations=10"),
    ),
)


def section_nntune(out: str, results: dict) -> str:
    """`avss tune configs/tune_nnfbl_2dof.toml` (`NNTUNE_RUNS`): each run's loss from the first
    iteration to the mean of its last 5, its selection on the exact plant, and the networks'
    fit to the design model's Lie derivatives on the starting loop's states, before and after."""
    import csv

    rows, res = [], {}
    for d, label, sets in NNTUNE_RUNS:
        path = os.path.join(out, d)
        argv = ["tune", os.path.join(CONFIGS, "tune_nnfbl_2dof.toml"), "--out", path, "--quiet"]
        for a in sets:
            argv += ["--set", a]
        _main(argv)
        with open(os.path.join(path, "metrics.json")) as f:
            m = json.load(f)
        with open(os.path.join(path, "history.csv"), newline="") as f:
            hist = list(csv.DictReader(f))
        loss = [float(h["loss"]) for h in hist]
        last5 = float(np.mean(loss[-5:]))
        feasible = [int(h["iteration"]) for h in hist if h.get("val_feasible") == "True"]
        v, sel = m["after"]["validation"], m["selection"]
        fit = m["after"].get("networks", {}).get("fit_on_identified_loop")
        res[d] = {
            "loss_first": loss[0],
            "loss_last5": last5,
            "feasible_iterations": feasible,
            "validation": v,
            "selection": sel,
            "fit": fit,
        }
        chosen = (
            f"iteration {sel['iteration']} of {sel['iterations_run']} ({len(feasible)} feasible)"
            if feasible
            else f"none of {sel['iterations_run'] + 1} feasible"
        )
        nums = (v["J_mean"], v["rise_max"], v["overshoot_max"], 1e3 * v["settle_max"])
        val = " | ".join(_g(x) for x in nums) if feasible else "| | |"
        trained = m["after"].get("networks", {}).get("trained", [])
        fits = " | ".join(
            f"{100 * fit['before'][f'{k}_fit']:.1f} → {100 * fit['after'][f'{k}_fit']:.1f} %"
            if k in trained
            else ""
            for k in ("g", "f")
        )
        rows.append(
            f"| {label} | {_g(loss[0], 4)} → {_g(last5, 4)} ({last5 / loss[0]:.2f}x) | {chosen} | {val} "
            f"| {v['n_meet']}/{v['n']} | {fits} |"
        )
    results["nntune"] = res
    lines = [
        "| trained | loss: first → mean of last 5 | selected (validated: targets and settling) "
        "| J (mean) | rise [s] | overshoot [%] | settling [mm] | validation runs meeting rise & overshoot "
        "| G~ fit (1 - NRMSE) | F~ fit |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    return "\n".join(lines)


def section_roadclass(out: str, results: dict) -> str:
    """`avss sweep configs/sweep_road_class.toml`: ISO 8608 classes A-D x 5 speeds, ratios to
    passive of the runs with status ok (each paired with passive's run on the same scenario)."""
    import csv

    d = os.path.join(out, "sweep_road_class")
    _main(["sweep", os.path.join(CONFIGS, "sweep_road_class.toml"), "--out", d, "--no-figures"])
    with open(os.path.join(d, "sweep.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    names = list(dict.fromkeys(r["controller"] for r in rows))
    by = {n: {r["scenario"]: r for r in rows if r["controller"] == n} for n in names}
    base = by["passive"]
    cls = {1.6e-5: "A", 6.4e-5: "B", 2.56e-4: "C", 1.024e-3: "D"}

    def where(r):
        g = float(r["road.Gd0"])
        c = next((v for k, v in cls.items() if math.isclose(k, g, rel_tol=1e-6)), f"Gd0 {g:g}")
        return f"{c}, {float(r['road.V']):g} m/s"

    lines = [
        f"| controller | runs ok (of {len(base)}) | a_w x passive: median (min..max) "
        "| RMS tyre load x passive: median (min..max) | peak tyre load / static: median (max) "
        "| beats passive on a_w |",
        "|---|---|---|---|---|---|",
    ]
    fails, out_json = [], {}
    for n in names:
        ok = {k: r for k, r in by[n].items() if r["status"] == "ok"}
        aw = np.array(
            [float(r["body_acc_wk_rms"]) / float(base[k]["body_acc_wk_rms"]) for k, r in ok.items()]
        )
        tl = np.array(
            [float(r["tyre_load_rms_ratio"]) / float(base[k]["tyre_load_rms_ratio"]) for k, r in ok.items()]
        )
        pk = np.array([float(r["tyre_load_ratio_peak"]) for r in ok.values()])
        lines.append(
            f"| {n} | {len(ok)} | {_g(np.median(aw))} ({_g(aw.min())}..{_g(aw.max())}) "
            f"| {_g(np.median(tl))} ({_g(tl.min())}..{_g(tl.max())}) | {_g(np.median(pk))} ({_g(pk.max())}) "
            f"| {int((aw < 1).sum())} of {len(ok)} |"
        )
        bad = [r for r in by[n].values() if r["status"] != "ok"]
        if bad:
            kinds = sorted({r["status"] for r in bad})
            fails.append(f"{n}: {len(bad)} ({', '.join(kinds)}; {'; '.join(where(r) for r in bad)})")
        out_json[n] = {
            "n_ok": len(ok),
            "aw_median": float(np.median(aw)),
            "n_beats_passive_aw": int((aw < 1).sum()),
        }
    pa = sorted(base.values(), key=lambda r: float(r["body_acc_wk_rms"]))
    lines += [
        "",
        "Runs that failed: " + ("; ".join(fails) if fails else "none") + ". Passive's a_w runs from "
        f"{float(pa[0]['body_acc_wk_rms']):.2g} m/s^2 ({where(pa[0])}) to "
        f"{float(pa[-1]['body_acc_wk_rms']):.2g} m/s^2 ({where(pa[-1])}).",
    ]
    results["roadclass"] = out_json
    return "\n".join(lines)


def section_tunerandom(out: str, results: dict) -> str:
    """`python -m experiments.tune_vs_random`: `avss tune configs/tune_fbl_2dof.toml` against
    random search in the tuner's neighbourhood with the same budget and validation (5 seeds)."""
    from experiments import tune_vs_random

    r = tune_vs_random.run(seeds=5, log=lambda m: print(f"[reproduce] {m}", file=sys.stderr, flush=True))
    results["tunerandom"] = r
    return tune_vs_random.markdown(r)


def section_skytune(out: str, results: dict) -> str:
    """`avss tune configs/tune_fbl_sky.toml`: the skyhook FBL tuned with comfort and
    tyre-load terms on the eq (5) bump; before/after on the exact plant against passive (`avss run`
    of its `tuned.toml`), the first iterate's loss terms, and both controllers on ISO 8608 C at
    20 m/s (`avss run configs/sweep_road_class.toml` with the start's and the tuned settings)."""
    import csv
    import tomllib

    cfg = os.path.join(CONFIGS, "tune_fbl_sky.toml")
    d = os.path.join(out, "tune_sky")
    _main(["tune", cfg, "--out", d, "--quiet"])
    with open(os.path.join(d, "metrics.json")) as f:
        m = json.load(f)
    with open(cfg, "rb") as f:
        tcfg = tomllib.load(f)["tune"]
    run_d = os.path.join(out, "run_tune_sky")
    _main(["run", os.path.join(d, "tuned.toml"), "--out", run_d, "--ensemble", "0"])
    with open(os.path.join(run_d, "metrics.json")) as f:
        pm = json.load(f)["passive"]
    sel = m["selection"]
    lines = [
        "| fbl_sky | poles (rad/s) | sky [s] | J | rise [s] | overshoot [%] | a_w [m/s^2] (x passive) "
        "| RMS tyre load / static (x passive) | peak tyre load / static | time off ground [s] "
        "| validation runs meeting |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    sc = {}
    for when, label in (
        ("before", "before"),
        ("after", f"after (iteration {sel['iteration']} of {sel['iterations_run']})"),
    ):
        a = m[when]
        s = sc[when] = a["tuning"]["scenarios"][0]
        v = a["validation"]
        lines.append(
            f"| {label} | {_poles(a['poles'])} | {a['sky']:.3g} | {s['J']:.3g} | {_g(s['rise_time_s'])} "
            f"| {_g(s['overshoot_pct'])} | {s['body_acc_wk_rms']:.4g} "
            f"({s['body_acc_wk_rms'] / pm['body_acc_wk_rms']:.3g}) | {s['tyre_load_rms_ratio']:.3g} "
            f"({s['tyre_load_rms_ratio'] / pm['tyre_load_rms_ratio']:.3g}) | {s['tyre_load_ratio_peak']:.3g} "
            f"| {s['time_off_ground_s']:.3g} | {v['n_meet']}/{v['n']} |"
        )
    with open(os.path.join(d, "history.csv"), newline="") as f:
        h0 = next(csv.DictReader(f))
    wc, wt = float(tcfg["w_comfort"]), float(tcfg["w_tyre"])
    b, a = sc["before"], sc["after"]
    iso = {}
    for label, sets in (
        ("start", ["controllers.fbl_sky.prefilter_pole=80.0"]),
        (
            "tuned",
            [
                "controllers.fbl_sky.prefilter_pole=80.0",
                f"controllers.fbl_sky.poles={json.dumps(m['after']['poles'])}",
                f"controllers.fbl_sky.sky={m['after']['sky']!r}",
            ],
        ),
    ):
        rd = os.path.join(out, f"run_iso_sky_{label}")
        argv = ["run", os.path.join(CONFIGS, "sweep_road_class.toml"), "--out", rd, "--ensemble", "0"]
        _main(argv + [x for kv in sets for x in ("--set", kv)])
        with open(os.path.join(rd, "metrics.json")) as f:
            r = json.load(f)["fbl_sky"]
        iso[label] = (r["status"], r["ratio_to_passive"]["body_acc_wk_rms"])

    def iso_txt(label):
        status, ratio = iso[label]
        how = "runs through" if status == "ok" else f"fails ({status}; measured up to the failure)"
        return f"{how} at {ratio:.3g}x passive's a_w"

    lines += [
        "",
        f"Passive on this bump: a_w {pm['body_acc_wk_rms']:.3g} m/s^2, RMS tyre load "
        f"{pm['tyre_load_rms_ratio']:.3g} x static. The first iterate's loss of {float(h0['loss']):.3g} "
        f"has overshoot and rise penalties of {float(h0['p_overshoot']):.3g} and {float(h0['p_rise']):.2g}, "
        f"against {wc:g} x {float(h0['p_comfort']):.3g} for comfort and {wt:g} x "
        f"{float(h0['p_tyre']):.2g} for the tyre. Tuning changes a_w by "
        f"{100 * (a['body_acc_wk_rms'] / b['body_acc_wk_rms'] - 1):+.1f} % and the RMS tyre load by "
        f"{100 * (a['tyre_load_rms_ratio'] / b['tyre_load_rms_ratio'] - 1):+.1f} %. On ISO 8608 C at "
        f"20 m/s (prefilter 80 rad/s) the starting controller {iso_txt('start')}, the tuned one "
        f"{iso_txt('tuned')}.",
    ]
    results["skytune"] = {"metrics": m, "iso": iso}
    return "\n".join(lines)


BOUND_ROADS = ("A", "B", "C", "D")
BOUND_SPEEDS = (10.0, 20.0, 30.0)
BOUND_ITERATIONS = 150
# classes where the passive car's own wheel leaves the road (class D: 0.06 s of the 2 s at 20 m/s),
# so that a bound held to tyre contact has no feasible input: there it is not
BOUND_NO_CONTACT = ("D",)
COMFORT_LAW = "preview"  # configs/bound_comfort.toml's comfort law; the others track travel


def section_bound(out: str, results: dict) -> str:
    """`avss bound`: J on the paper scenario from the best controller's input, and a_w on
    `configs/bound_comfort.toml` over `BOUND_ROADS x BOUND_SPEEDS` from the zero input (which
    ends lower there than the controllers' inputs: the problem is not convex), with the figure
    of a_w / passive against the road class."""
    d = os.path.join(out, "bound")
    it = str(BOUND_ITERATIONS)
    j_dir = os.path.join(d, "paper_J")
    # every Table 4 controller lifts the wheel at the bump (the linear tyre pulls it back): J's
    # bound is not held to tyre contact either
    j_args = [
        "--objective",
        "J",
        "--start",
        "best",
        "--no-contact",
        "--iterations",
        it,
        "--set",
        "ensemble.n=0",
    ]
    _main(["bound", os.path.join(CONFIGS, "paper.toml"), *j_args, "--out", j_dir, "--quiet"])
    with open(os.path.join(j_dir, "bound.json")) as f:
        bj = json.load(f)
    rows, res = [], {"paper_J": bj, "comfort": {}}
    for cls in BOUND_ROADS:
        for V in BOUND_SPEEDS:
            sub = os.path.join(d, f"{cls}{V:g}")
            road = ["--set", f'road.road_class="{cls}"', "--set", f"road.V={V!r}"]
            if cls in BOUND_NO_CONTACT:
                road.append("--no-contact")
            _main(
                [
                    "bound",
                    os.path.join(CONFIGS, "bound_comfort.toml"),
                    "--iterations",
                    it,
                    *road,
                    "--out",
                    sub,
                ]
            )
            with open(os.path.join(sub, "bound.json")) as f:
                b = json.load(f)
            res["comfort"][f"{cls}{V:g}"] = b
            ctrl = b["controllers"]
            trackers = {
                n: c for n, c in ctrl.items() if n not in ("passive", COMFORT_LAW) and c["status"] == "ok"
            }
            best = min(trackers, key=lambda n: trackers[n]["body_acc_wk_rms"])
            cells = (
                _g(ctrl["passive"]["body_acc_wk_rms"]),
                _ratios(ctrl[COMFORT_LAW]),
                f"{best}: {_ratios(trackers[best])}",
                _ratios(b["bound"]),
                "yes" if b["below_every_controller"] else "no",
                f"{_g(100 * b['last10_rel_change'], 2)} %",
            )
            rows.append(f"| {cls} | {V:g} | " + " | ".join(cells) + " |")
    results["bound"] = res
    _roadclass_figure(res["comfort"], os.path.join(d, "roadclass.png"))
    c = bj["controllers"]
    act = {n: v["J"] for n, v in c.items() if v["status"] == "ok"}
    lines = [
        f"Paper scenario (eq (5) bump, the 2 cm steps), J of eq (17): the bound is {_g(bj['bound']['J'], 4)} "
        f"(from `{bj['start']['controller']}`'s input, J {_g(bj['start']['value'], 4)}), against "
        f"`pid` {_g(c['pid']['J'], 4)}, `fbl_tuned` {_g(c['fbl_tuned']['J'], 4)} and `fbl_2dof` "
        f"{_g(c['fbl_2dof']['J'], 4)} (tyre contact not imposed: every controller's wheel leaves the road at "
        "the bump); below every controller that runs to the end: "
        f"{'yes' if bj['below_every_controller'] else 'no'} ({len(act)} of them).",
        "",
        "Each entry `a / t / s` is a ratio to the passive car on the same road: Wk-weighted RMS body "
        "acceleration `a_w`, RMS dynamic tyre load, and travel peak (the stroke used); `(status)` marks "
        "a run that did not reach the end.",
        "",
        f"| class | V [m/s] | passive a_w [m/s^2] | `{COMFORT_LAW}` (comfort law) | best travel tracker "
        "| bound | bound below every controller | last 10 iterations: change |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
    ]
    return "\n".join(lines)


def section_comfortlaw(out: str, results: dict) -> str:
    """`avss tune configs/tune_preview.toml` (the comfort law: its start fitted to the bound, its
    selection on the validation roads), then the tuned law of `configs/comfort_iso.toml` on 5 s of
    each of `BOUND_ROADS` at 20 m/s with no travel steps, against the passive car, with its
    sensitivity to 1e-14 of the sprung mass."""
    from avss_jax.config import build
    from avss_jax.sim.experiment import evaluate_jit

    d = os.path.join(out, "tune_preview")
    _main(["tune", os.path.join(CONFIGS, "tune_preview.toml"), "--out", d, "--quiet"])
    with open(os.path.join(d, "metrics.json")) as f:
        m = json.load(f)
    b, a = m["before"], m["after"]
    res = {"tune": m, "roads": {}}
    rows = []
    for cls in BOUND_ROADS:
        sets = [f'road.road_class="{cls}"', "road.V=20.0", "reference.levels=[0.0,0.0,0.0]", "ensemble.n=0"]
        cfg = cli.read_config(os.path.join(CONFIGS, "comfort_iso.toml"), sets)
        runs = {}
        for rel in (0.0, 1e-14):
            c = copy.deepcopy(cfg)
            c["plant"]["ms"] = float(c["plant"]["ms"]) * (1 + rel)
            sc = build(c)
            runs[rel] = {
                n: evaluate_jit(sc.plant, sc.road, sc.controllers[n], sc.reference, sc.sim, sc.metrics)
                for n in ("passive", COMFORT_LAW)
            }
        (sol, mc), (_, mp) = runs[0.0][COMFORT_LAW], runs[0.0]["passive"]
        dy = float(np.max(np.abs(np.asarray(runs[1e-14][COMFORT_LAW][0].y) - np.asarray(sol.y))))
        r = {k: float(mc[k]) / float(mp[k]) for k in ("body_acc_wk_rms", "tyre_load_rms_ratio", "travel_max")}
        status = "ok" if int(mc["status"]) == 0 else f"status {int(mc['status'])}"
        res["roads"][cls] = {**r, "status": status, "dy_1e-14_m": dy, "travel_max_m": float(mc["travel_max"])}
        rows.append(
            f"| {cls} | {_g(float(mp['body_acc_wk_rms']))} | {_g(r['body_acc_wk_rms'])} | "
            f"{_g(r['tyre_load_rms_ratio'])} | {_g(1e3 * float(mc['travel_max']))} | {status} | {_g(dy, 2)} |"
        )
    results["comfortlaw"] = res
    start = m["start"]
    lines = [
        f"`avss tune configs/tune_preview.toml` (class B, 20 m/s): the law fitted to the bound's inputs "
        f"(bound a_w {_g(start.get('bound_a_w'))} m/s^2 on tuning road 0) rides at a_w / passive "
        f"{_g(b['aw_ratio_mean'])} (worst {_g(b['aw_ratio_max'])}) on the {b['n']} validation roads; the "
        f"selected iterate ({m['selection']['iteration']} of {m['selection']['iterations_run']}) at "
        f"{_g(a['aw_ratio_mean'])} (worst {_g(a['aw_ratio_max'])}), tyre load at most "
        f"{_g(a['tyre_ratio_max'])} x passive's.",
        "",
        "The tuned law (`configs/comfort_iso.toml`), 5 s at 20 m/s, no travel steps, as ratios to passive:",
        "",
        "| class | passive a_w [m/s^2] | a_w / passive | tyre load RMS / passive | travel peak [mm] "
        "| status | 1e-14 of ms moves y by [m] |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]
    return "\n".join(lines)


def section_tyre(out: str, results: dict) -> str:
    """`avss run configs/paper.toml` (the bump, every Table 4 controller) and the comfort law on
    class B at 20 m/s (no steps), each with the paper's linear tyre and with `plant.tyre =
    "unilateral"`."""
    res, rows = {}, []
    for tyre in ("linear", "unilateral"):
        d = os.path.join(out, f"tyre_{tyre}")
        sets = ["--set", f'plant.tyre="{tyre}"', "--set", "ensemble.n=0"]
        _main(["run", os.path.join(CONFIGS, "paper.toml"), *sets, "--out", d])
        with open(os.path.join(d, "metrics.json")) as f:
            res[tyre] = {n: v for n, v in json.load(f).items() if isinstance(v, dict) and "J" in v}
        d = os.path.join(out, f"tyre_{tyre}_comfort")
        road = ["--set", 'road.road_class="B"', "--set", "reference.levels=[0.0,0.0,0.0]"]
        _main(["run", os.path.join(CONFIGS, "comfort_iso.toml"), *sets, *road, "--out", d])
        with open(os.path.join(d, "metrics.json")) as f:
            res[f"{tyre}_comfort"] = json.load(f)
    lin, uni = res["linear"], res["unilateral"]

    def pair(n, k, digits=3):
        return f"{_g(lin[n][k], digits)} → {_g(uni[n][k], digits)}"

    for n in lin:
        rows.append(
            f"| {n} | {lin[n]['status']} → {uni[n]['status']} | {pair(n, 'J', 4)} | "
            f"{pair(n, 'overshoot_pct')} | {pair(n, 'time_off_ground_s')} | "
            f"{pair(n, 'tyre_load_rms_ratio')} |"
        )
    results["tyre"] = res
    c = {t: res[f"{t}_comfort"]["preview"]["ratio_to_passive"] for t in ("linear", "unilateral")}
    lines = [
        "`avss run configs/paper.toml` (eq (5) bump, 2 cm steps), linear tyre → unilateral tyre:",
        "",
        "| controller | status | J | overshoot [%] | time off the road [s] | tyre load RMS / static |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        "The comfort law on 5 s of ISO 8608 class B at 20 m/s, no steps (`configs/comfort_iso.toml`): a_w / "
        f"passive {_g(c['linear']['body_acc_wk_rms'])} → {_g(c['unilateral']['body_acc_wk_rms'])}, "
        f"tyre load RMS / passive {_g(c['linear']['tyre_load_rms_ratio'])} → "
        f"{_g(c['unilateral']['tyre_load_rms_ratio'])}.",
    ]
    return "\n".join(lines)


def _ratios(entry: dict) -> str:
    """`a_w / tyre / travel` of a bound.json entry as ratios to passive."""
    r = entry["ratio_to_passive"]
    text = " / ".join(_g(r[k]) for k in ("body_acc_wk_rms", "tyre_load_rms_ratio", "travel_max"))
    return text if entry["status"] == "ok" else f"{text} ({entry['status']})"


def _roadclass_figure(comfort: dict, path: str) -> None:
    """a_w / passive against the road class, one line per controller and speed, the bound shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(BOUND_SPEEDS), figsize=(10, 3.4), sharey=True)
    x = np.arange(len(BOUND_ROADS))
    for ax, V in zip(axes, BOUND_SPEEDS):
        bs = [comfort[f"{c}{V:g}"] for c in BOUND_ROADS]
        names = [n for n in bs[0]["controllers"] if n != "passive"]
        for n in names:
            ax.semilogy(
                x,
                [b["controllers"][n]["ratio_to_passive"]["body_acc_wk_rms"] for b in bs],
                "o-",
                lw=1,
                label=n,
            )
        bound = [b["bound"]["ratio_to_passive"]["body_acc_wk_rms"] for b in bs]
        ax.fill_between(x, 1e-2, bound, color="0.8", label="below the bound: no controller")
        ax.semilogy(x, bound, "k-", lw=2, label="bound")
        ax.axhline(1.0, color="k", ls=":", lw=1, label="passive")
        ax.set(xticks=x, xticklabels=BOUND_ROADS, xlabel="ISO 8608 class", title=f"{V:g} m/s", ylim=(0.3, 30))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("a_w / passive")
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def section_bode(out: str, results: dict) -> str:
    """`python -m experiments.bode`'s responses (no figures): each controller's largest excited
    |z| of the sampled loop and, where stable, its body-acceleration peak."""
    from experiments import bode

    f, H, radius, _ = bode.responses(os.path.join(CONFIGS, "sweep_road_class.toml"), bode.SMOOTH)
    lines = [
        "| controller | largest excited abs(z) | drawn | body acceleration peak (m/s^2 per m of road) |",
        "|---|---|---|---|",
    ]
    for name in H:
        a = np.abs(H[name]["body_acc"])
        i = int(np.argmax(a))
        peak = f"{a[i]:.4g} at {f[i]:.2g} Hz" if radius[name] < 1 else "no steady response"
        lines.append(f"| {name} | {radius[name]:.6g} | {'yes' if radius[name] < 1 else 'no'} | {peak} |")
    results["bode"] = {n: float(radius[n]) for n in H}
    return "\n".join(lines)


def _cell(v) -> str:
    return str(v).replace("|", "\\|")


def section_perf(out: str, results: dict, path: str = BENCH_RESULTS) -> str:
    """The Performance block: every row and target of `benchmarks/results.json` (written by
    `python -m benchmarks.run`), with the machine, date and load it records. Timings depend on the
    machine, so nothing is re-measured here; `tests/test_reproduce.py` checks that the published
    block (docs/performance.md) equals the rendering of the committed file."""
    with open(path) as f:
        r = json.load(f)
    m, v = r.get("machine", {}), r.get("versions", {})
    la0, la1 = m.get("load_avg_start"), m.get("load_avg_end")
    load = ""
    if la0:
        load = f"; load average (1 min) {la0[0]:.1f} at the start"
        if la1:
            load += f", {la1[0]:.1f} at the end"
    wall = r.get("total_wall_s")
    head = (
        f"`{r.get('command', 'python -m benchmarks.run')}`, {r.get('date', 'date not recorded')}: "
        f"{m.get('cpu_model') or m.get('processor') or 'CPU not recorded'}, {m.get('cpu_count')} cores, "
        f"{len(m.get('jax_devices', []))} JAX device(s) in the parent process, Python {m.get('python')}, "
        f"jax {v.get('jax')}{load}" + (f"; {wall / 60:.0f} min in all." if wall else ".")
    )
    lines = [head]
    merged = r.get("merged", [])
    if merged:
        items = []
        for mg in merged:
            la = mg.get("load_avg_start"), mg.get("load_avg_end")
            load = f", load {la[0][0]:.1f} → {la[1][0]:.1f}" if la[0] and la[1] else ""
            items.append(f"`{mg.get('command')}` on {mg.get('date')}{load}")
        lines += [
            "",
            "Workloads replaced since by later runs merged into the file (the workloads named by their "
            "`--only`; the machine is not recorded per merge): " + "; ".join(items) + ".",
        ]
    lines += ["", "| workload | metric | value | note |", "|---|---|---|---|"]
    for name, w in r.get("workloads", {}).items():
        if "rows" in w:
            lines += [
                "| " + " | ".join(_cell(c) for c in (list(row) + ["", "", "", ""])[:4]) + " |"
                for row in w["rows"]
            ]
        else:
            why = w.get("skipped") or (
                "failed: " + (w.get("failed") or "").strip().splitlines()[-1:][0]
                if w.get("failed")
                else "no rows"
            )
            lines.append(f"| {name} | not run | | {_cell(why)} |")
    lines += ["", "| target | value | goal | met |", "|---|---|---|---|"]
    for t in r.get("targets", []):
        lines.append(
            f"| {t['name']} | {t['value']:.4g} | {t['target']:.4g} | {'yes' if t['met'] else '**no**'} |"
        )
    n_met = sum(bool(t["met"]) for t in r.get("targets", []))
    lines += ["", f"{n_met} of {len(r.get('targets', []))} targets met in this run."]
    results["perf"] = {"date": r.get("date"), "n_targets": len(r.get("targets", [])), "n_met": n_met}
    return "\n".join(lines)


def section_headline(out: str, results: dict, path: str = BENCH_RESULTS) -> str:
    """The README's performance line: `avss sweep` against the hand-written Numba loop on the
    same scenarios (`results.json`'s `headline`, from `bench_sweep_vs_numba`)."""
    with open(path) as f:
        r = json.load(f)
    h = r.get("headline")
    if not h:
        return (
            "No `avss sweep` / Numba figure in `benchmarks/results.json`: `python -m benchmarks.run --quick`."
        )
    p, b = h["pid"], h["fbl"]
    date = r.get("workloads", {}).get("bench_sweep_vs_numba", {}).get("date") or r.get("date", "?")
    results["headline"] = {
        k: {"steady_x": h[k]["steady_x"], "end_to_end_x": h[k]["end_to_end_x"]} for k in ("pid", "fbl")
    }
    return (
        f"`avss sweep` against the same closed loop hand-written with Numba (`prange` over the "
        f"scenarios), {p['n']} sprung masses under the eq (5) bump, 5 s, on the {p['devices']} cores "
        f"of the benchmark machine ({date[:10]}): **x{p['steady_x']:.2f} (PID), "
        f"x{b['steady_x']:.2f} (FBL)** the Numba loop's scenarios/s in the sweep's steady chunks, with "
        f"every metric of a row; x{p['end_to_end_x']:.2f} and x{b['end_to_end_x']:.2f} end to end "
        f"(import, compilation and writing included). The PID's J equals Numba's to "
        f"{p['equal_J_max_abs_diff']:.0e}. Details and every other figure: "
        "[Performance](docs/performance.md)."
    )


def section_sweepbench(out: str, results: dict, path: str = BENCH_SWEEP) -> str:
    """Sweep throughput and the 100k-scenario sweep's memory, rendered from the committed
    `benchmarks/sweep_full.json` (`python -m benchmarks.bench_sweep --json ...`, full mode)."""
    with open(path) as f:
        r = json.load(f)
    raw = r["raw"]
    thr = raw["throughput"]
    devs = sorted(thr, key=int)
    sizes = sorted({int(b) for d in devs for b in thr[d]})
    horizon = next(
        (
            re.search(r"([0-9.]+) s horizon", row[1]).group(1)
            for row in r.get("rows", [])
            if re.search(r"B=\d+ runs/s.*?([0-9.]+) s horizon", row[1])
        ),
        "?",
    )
    lines = [
        "Scenario-controller runs/s of `configs/sweep_random.toml` (PID and exact FBL), "
        f"{horizon} s horizon, median chunk after the first, each device count in its own process:",
        "",
        "| chunk | " + " | ".join(str(b) for b in sizes) + " |",
        "|---" * (len(sizes) + 1) + "|",
    ]
    label = {"1": "1 device"}
    for d in devs:
        cells = [f"{thr[d][str(b)]['runs_per_s']:.0f}" if str(b) in thr[d] else "" for b in sizes]
        lines.append(f"| {label.get(d, f'{d} host devices')} | " + " | ".join(cells) + " |")
    if "1" in thr and len(devs) > 1:
        d = devs[-1]
        cells = [
            f"{thr[d][str(b)]['runs_per_s'] / thr['1'][str(b)]['runs_per_s']:.2f}"
            if str(b) in thr[d] and str(b) in thr["1"]
            else ""
            for b in sizes
        ]
        lines.append("| ratio | " + " | ".join(cells) + " |")
    first = [e["first_chunk_s"] for d in devs for e in thr[d].values()]
    rss = [e["peak_rss_mib"] for d in devs for e in thr[d].values()]
    lines += [
        "",
        f"First chunk (compile + run) {min(first):.0f}-{max(first):.0f} s; peak RSS "
        f"{min(rss) / 1024:.1f}-{max(rss) / 1024:.1f} GiB. "
        f"J on 1 vs {devs[-1]} devices differs by up to {raw['max_rel_diff_J_1_vs_2_dev']:.2g} relative.",
    ]
    mem = raw.get("memory_100k")
    row = next((row for row in r.get("rows", []) if row[1].startswith("100k")), None)
    if mem:

        def find(pat, text, default="?"):
            hit = re.search(pat, text or "")
            return hit.group(1) if hit else default

        t = find(r"([0-9.]+) s horizon", row and row[1])
        nc = find(r"x (\d+) controllers", row and row[1])
        chunk = find(r"chunk (\d+)", row and row[3])
        ok = "finished" if mem["rc"] == 0 else f"exited {mem['rc']}"
        lines.append(
            f"100k scenarios (`avss sweep configs/sweep_random.toml --set sweep.n=100000`, {nc} controllers, "
            f"{t} s horizon, chunks of {chunk}, in a fresh process) {ok} in {int(mem['wall_s'] // 60)} min "
            f"{mem['wall_s'] % 60:.0f} s with a peak resident memory of {mem['peak_rss_mib']:.0f} MiB."
        )
    merged = raw.get("merged", [])  # `bench_sweep --memory-only`: the 100k run re-measured alone
    if merged:
        m = merged[-1]
        was = "; ".join(
            f"{int(p['previous_wall_s'] // 60)} min {p['previous_wall_s'] % 60:.0f} s, "
            f"{p['previous_peak_rss_mib']:.0f} MiB"
            for p in merged
            if p.get("previous_wall_s") is not None
        )
        lines.append(
            f"That 100k run is from `{m['command']}` on {m['date']}, load {m['load_avg_start'][0]:.1f} → "
            f"{m['load_avg_end'][0]:.1f}; the throughput table is from the full run before it."
            + (f" The runs it replaced, oldest first: {was}." if was else "")
        )
    results["sweepbench"] = {"sizes": sizes, "devices": devs}
    return "\n".join(lines)


RUNNERS = {
    "model": section_model,
    "zeros": section_zeros,
    "zn": section_zn,
    "identify": section_identify,
    "tune": section_tune,
    "starts": section_starts,
    "tail": section_tail,
    "paper": section_paper,
    "accuracy": section_accuracy,
    "sweep": section_sweep,
    "comfort": section_comfort,
    "nnfbl": section_nnfbl,
    "nncontrol": section_nncontrol,
    "nntune": section_nntune,
    "roadclass": section_roadclass,
    "skytune": section_skytune,
    "tunerandom": section_tunerandom,
    "bound": section_bound,
    "comfortlaw": section_comfortlaw,
    "tyre": section_tyre,
    "bode": section_bode,
    "perf": section_perf,
    "headline": section_headline,
    "sweepbench": section_sweepbench,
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/reproduce", help="output folder (default results/reproduce)")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    ap.add_argument("--update-readme", action="store_true", help="write the blocks into README.md and docs/")
    args = ap.parse_args(argv)
    blocks = run(args.out, args.only)
    if args.update_readme:
        files = published.write_blocks(blocks)
        for name in blocks:
            for src, dst in FIGURES.get(name, ()):
                os.makedirs(os.path.dirname(os.path.join(ROOT, dst)), exist_ok=True)
                shutil.copyfile(os.path.join(args.out, src), os.path.join(ROOT, dst))
                files.append(dst)
        print(f"[reproduce] updated {', '.join(blocks)} in {', '.join(files)}", file=sys.stderr)
    print(f"[reproduce] wrote {args.out}/ ({', '.join(f'{b}.md' for b in blocks)}, results.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
