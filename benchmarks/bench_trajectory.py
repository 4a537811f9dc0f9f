"""Workload a: one 5 s closed-loop trajectory, Ts = 1 ms, eq (5) bump, PID and FBL.

Three implementations of the same sampled loop (controller at Ts, zero-order hold):

- **jax**: `avss_jax.simulate_jit` with its default solver (RK4, one step per sample);
- **numpy_rk4**: a plain NumPy RK4 loop with the same step count (5000 steps);
- **scipy_ivp**: `scipy.integrate.solve_ivp` (RK45) once per sample.

Accuracy. The closed loops here are hypersensitive: with the PID at the rail (it saturates on
about half the samples) or the FBL's floor/saturation switching, a 1e-15 m change of x0 moves the
travel by 0.3 mm (PID) to 3.5 cm (FBL). A closed-loop trajectory therefore has no converged
reference, and comparing two closed-loop runs only measures that amplification. So each method's
*integration* accuracy is measured on the trajectory the closed loop visits: the input sequence
of the JAX closed-loop run is replayed open-loop through each integrator, and the maximum travel
error is taken against a converged solve of the same replay (diffrax Dopri8, adaptive,
rtol 1e-10, atol 1e-12, one solve per sample). That is the "matched accuracy" of the comparison.

The baselines' FBL calls a jitted JAX `lie_derivatives` once per sample (a NumPy script would
need the 4th Lie derivative derived by hand); the PID is plain Python.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import avss_jax as av
from avss_jax.controllers import AbstractController
from avss_jax.controllers.fbl import FBL, lie_derivatives
from avss_jax.controllers.pid import PID
from avss_jax.model.poles import to_arrays

from . import target, timed

# FBL with the fast poles of the tests (the paper's eq (39) poles leave the travel limit under
# the bump, `docs/model.md#pole-set`; a failed run would stop early and flatter every timing).
FBL_POLES = [-30.0, -30.0, -35.0, -35.0]


def scenario():
    """The Table 1 plant, the eq (5) bump, the default step reference, 5 s at Ts = 1 ms."""
    plant = av.PlantParams()
    ctrls = {"pid": PID(), "fbl": FBL(plant.smoothed(), *to_arrays(FBL_POLES))}
    return plant, av.Bump(), av.StepSequence(), av.Simulator(), ctrls


def mass_J(m, plant, road, c, ref, sim):
    """`(J, status)` of one trajectory for sprung mass `m` (the FBL's design model follows it), J
    as the `b/*` rows define it: the `vmap(simulate)` path of a sweep row."""
    p = dataclasses.replace(plant, ms=m)
    cc = dataclasses.replace(c, model=p.smoothed()) if isinstance(c, FBL) else c
    s = av.simulate(p, road, cc, ref, sim)
    return jnp.mean(((s.y - s.y_ref) / 0.1) ** 2 + (s.u / p.u_max) ** 2), s.status


def mass_batch(ms, plant, road, c, ref, sim, st=None) -> dict:
    """`evaluate_batch` (every metric, online) with one trajectory per sprung mass in `ms` (the
    FBL's design model follows it; `st`: `MetricSettings`, default ones): the component-major
    batch that `avss sweep` runs on each device, for `bench_numba`, `profile_isa` and
    `profile_loop`."""
    p = dataclasses.replace(plant, ms=ms)
    cc, ca = c, av.batch_axes(c)
    if isinstance(c, FBL):
        cc, ca = dataclasses.replace(c, model=p.smoothed()), av.batch_axes(c, lambda q: q.model.ms)
    axes = (av.batch_axes(plant, lambda q: q.ms), av.batch_axes(road), ca, av.batch_axes(ref))
    st = av.MetricSettings() if st is None else st
    return av.evaluate_batch(p, road, cc, ref, sim, st, batch=ms.shape[0], axes=axes)


class Replay(AbstractController):
    """Plays back a recorded input sequence (for the open-loop accuracy replays)."""

    u: Float[Array, " n"]

    def init(self, plant, Ts):
        return jnp.zeros((), dtype=jnp.int32)

    def step(self, state, t, measurement, reference):
        return self.u[jnp.minimum(state, self.u.shape[0] - 1)], state + 1

    def counters(self, state):
        return {}


# ---------------------------------------------------------------- NumPy / SciPy implementations


def _np_params(p: av.PlantParams) -> dict:
    return {f: float(getattr(p, f)) for f in p.__dataclass_fields__}


def _np_vf(t, x, P, road, u):
    """Eqs (6)-(16), exact variant, consistent sign, in plain NumPy (as a script would)."""
    x1, x2, x3, x4, x5, x6 = x
    d = x2 - x1
    v = x4 - x3
    spring = P["ks_lin"] * d + P["ks_nl"] * d**3
    damper = P["bs_lin"] * v - P["bs_sym"] * np.abs(v) + P["bs_nl"] * np.sign(v) * np.sqrt(np.abs(v))
    susp = spring + damper
    act = P["A"] * x5
    z = P["Ps"] - np.sign(x6) * x5
    phi = np.sign(z) * np.sqrt(np.abs(z))
    s = t - road["t_start"]
    w = 0.5 * road["a"] * (1 - np.cos(2 * np.pi * road["V"] * s / road["lam"]))
    w = w if 0 <= s <= road["lam"] / road["V"] else 0.0
    spool = np.clip(P["Kv"] * u, -P["x6_max"], P["x6_max"])
    return np.array(
        [
            x3,
            x4,
            (susp + act) / P["ms"],
            (-susp - act - P["kt"] * x2) / P["mu"] + P["kt"] * w / P["mu"],
            P["gamma"] * phi * x6 - P["beta"] * x5 - P["alpha"] * P["A"] * (x3 - x4),
            -x6 / P["tau"] + spool / P["tau"],
        ]
    )


def _np_rk4(x, t, h, P, road, u):
    k1 = _np_vf(t, x, P, road, u)
    k2 = _np_vf(t + h / 2, x + h / 2 * k1, P, road, u)
    k3 = _np_vf(t + h / 2, x + h / 2 * k2, P, road, u)
    k4 = _np_vf(t + h, x + h * k3, P, road, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


_IVP_ATOL = np.array([1e-10, 1e-10, 1e-9, 1e-9, 1e-3, 1e-13])


def _ivp_step(x, t, h, P, road, u):
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda tt, xx: _np_vf(tt, xx, P, road, u), (t, t + h), x, rtol=1e-8, atol=_IVP_ATOL)
    return sol.y[:, -1]


class _NpPID:
    def __init__(self, c: PID, Ts):
        self.c = {k: float(getattr(c, k)) for k in ("Kp", "Ti", "Td", "alpha", "u_max", "direction")}
        self.Ts = Ts
        self.e = self.ef = self.I = 0.0

    def __call__(self, t, x, r):
        c, Ts = self.c, self.Ts
        e = r - (x[1] - x[0])
        cc = 2 * c["Td"] / Ts
        ef = ((1 + cc) * e + (1 - cc) * self.e - (1 - c["alpha"] * cc) * self.ef) / (1 + c["alpha"] * cc)
        I_new = self.I + Ts / (2 * c["Ti"]) * (ef + self.ef)
        u_raw = c["direction"] * c["Kp"] * (ef + I_new)
        u = min(max(u_raw, -c["u_max"]), c["u_max"])
        if abs(u_raw) > c["u_max"] and math.copysign(1, u_raw) == math.copysign(1, c["direction"] * ef):
            I_new = self.I
        self.e, self.ef, self.I = e, ef, I_new
        return u


class _NpFBL:
    """The FBL law in NumPy; the Lie derivatives from a jitted JAX call per sample."""

    def __init__(self, c: FBL, Ts):
        self.c = c
        self._lie = jax.jit(lambda x: lie_derivatives(x, c.model, 0.0))
        A, B, Ad, Bd = (np.asarray(m) for m in c.prefilter.matrices(Ts))
        self.A, self.B, self.Ad, self.Bd = A, B, Ad, Bd
        self.a = np.asarray(c.coeffs)
        self.z = np.zeros(4)
        self.g0 = float(lie_derivatives(jnp.zeros(6), c.model)[1])
        self.g_floor, self.u_max = float(c.g_floor), float(c.u_max)

    def __call__(self, t, x, r):
        z = self.z
        rd = np.concatenate([z, (self.A @ z + self.B * r)[3:]])
        self.z = self.Ad @ z + self.Bd * r
        L, g = self._lie(x)
        L, g = np.asarray(L), float(g)
        a = self.a
        e = L[:4] - rd[:4]
        nu = rd[4] - a[0] * e[3] - a[1] * e[2] - a[2] * e[1] - a[3] * e[0]
        floor = self.g_floor * abs(self.g0)
        if abs(g) < floor:
            g = math.copysign(floor, g) if g != 0 else floor
        u = (nu - L[4]) / g
        return min(max(u, -self.u_max), self.u_max)


def _np_loop(step, ctrl, P, road, ref, n, Ts, u_replay=None, n_sub=1):
    x = np.zeros(6)
    ys, us = np.empty(n), np.empty(n)
    h = Ts / n_sub
    for k in range(n):
        t = k * Ts
        ys[k] = x[1] - x[0]
        u = ctrl(t, x, ref(t)) if u_replay is None else u_replay[k]
        us[k] = u
        for i in range(n_sub):
            x = step(x, t + i * h, h, P, road, u)
    return ys, us


def _make_np_ctrl(name, c, Ts):
    return _NpPID(c, Ts) if name == "pid" else _NpFBL(c, Ts)


# ------------------------------------------------------------------------------------- the run


def run(quick: bool = True) -> dict:
    plant, road, ref, base_sim, ctrls = scenario()
    n, Ts = base_sim.n_steps, base_sim.Ts
    P = _np_params(plant)
    R = {k: float(getattr(road, k)) for k in ("a", "V", "lam", "t_start")}
    times, levels = np.asarray(ref.times), np.asarray(ref.levels)

    def np_ref(t):
        idx = int(np.sum(t >= times - 1e-12))
        return 0.0 if idx == 0 else float(levels[idx - 1])

    ref_sim = av.Simulator(adaptive=True, solver="dopri8", rtol=1e-10, atol=1e-12)
    rows, targets, raw = [], [], {}
    reps_np = 1 if quick else 3
    for name, c in ctrls.items():
        # Matched accuracy: the default one RK4 step per sample, or two where one step's error
        # on this controller's trajectory exceeds 1e-5 m (NumPy RK4 then takes the same steps).
        sol1 = av.simulate_jit(plant, road, c, ref, base_sim)
        replay = Replay(jnp.asarray(sol1.u))
        y_conv = np.asarray(eqx.filter_jit(av.simulate)(plant, road, replay, ref, ref_sim).y)
        err1 = float(
            np.max(np.abs(np.asarray(av.simulate_jit(plant, road, replay, ref, base_sim).y) - y_conv))
        )
        n_sub = 1 if err1 <= 1e-5 else 2
        sim = av.Simulator(n_sub=n_sub)
        # Every parameter traced (an argument), as in `simulate_jit`: none folded into the program.
        f = eqx.filter_jit(lambda p, rd, c, rf, sim=sim: av.simulate(p, rd, c, rf, sim))
        compile_s = timed(lambda: jax.block_until_ready(f(plant, road, c, ref)), 1)["median"]
        t_jax = timed(lambda: jax.block_until_ready(f(plant, road, c, ref)), 10 if quick else 30, warmup=1)
        sol = f(plant, road, c, ref)
        u_jax = np.asarray(sol.u)
        t_np = timed(
            lambda: _np_loop(_np_rk4, _make_np_ctrl(name, c, Ts), P, R, np_ref, n, Ts, n_sub=n_sub),
            reps_np,
        )
        t_ivp = timed(lambda: _np_loop(_ivp_step, _make_np_ctrl(name, c, Ts), P, R, np_ref, n, Ts), 1)
        # Accuracy on the replayed input sequence (module docstring).
        if n_sub != 1:
            replay = Replay(jnp.asarray(u_jax))
            y_conv = np.asarray(eqx.filter_jit(av.simulate)(plant, road, replay, ref, ref_sim).y)
        y_jax = np.asarray(av.simulate_jit(plant, road, replay, ref, sim).y)
        y_np, _ = _np_loop(_np_rk4, None, P, R, np_ref, n, Ts, u_replay=u_jax, n_sub=n_sub)
        y_ivp, _ = _np_loop(_ivp_step, None, P, R, np_ref, n, Ts, u_replay=u_jax)
        err = {
            "jax": float(np.max(np.abs(y_jax - y_conv))),
            "numpy_rk4": float(np.max(np.abs(y_np - y_conv))),
            "scipy_ivp": float(np.max(np.abs(y_ivp - y_conv))),
        }
        y_np_cl, _ = _np_loop(_np_rk4, _make_np_ctrl(name, c, Ts), P, R, np_ref, n, Ts, n_sub=n_sub)
        cl_div = float(np.max(np.abs(y_np_cl - np.asarray(sol.y))))
        r_np = t_np["median"] / t_jax["median"]
        r_ivp = t_ivp["median"] / t_jax["median"]
        raw[name] = {
            "status": int(sol.status),
            "n_sub": n_sub,
            "jax_default_n_sub1_error_m": err1,
            "compile_s": compile_s,
            "jax_s": t_jax,
            "numpy_rk4_s": t_np,
            "scipy_ivp_s": t_ivp,
            "max_travel_error_m": err,
            "closed_loop_numpy_vs_jax_m": cl_div,
            "speedup_vs_numpy_rk4": r_np,
            "speedup_vs_scipy_ivp": r_ivp,
        }
        rows += [
            (
                f"a/{name}",
                f"jax run (ms), n_sub={n_sub}",
                f"{t_jax['median'] * 1e3:.2f}",
                f"[{t_jax['min'] * 1e3:.2f}, {t_jax['max'] * 1e3:.2f}] err {err['jax']:.1e} m; "
                f"compile {compile_s:.2f} s",
            ),
            (
                f"a/{name}",
                "numpy RK4 (ms)",
                f"{t_np['median'] * 1e3:.0f}",
                f"x{r_np:.0f} vs jax; err {err['numpy_rk4']:.1e} m",
            ),
            (
                f"a/{name}",
                "scipy ivp/sample (ms)",
                f"{t_ivp['median'] * 1e3:.0f}",
                f"x{r_ivp:.0f} vs jax; err {err['scipy_ivp']:.1e} m",
            ),
        ]
        ok = max(err.values()) <= 1e-5
        for tname, value, goal in (
            (f"a.{name}.speedup_vs_scipy_ivp", r_ivp, 1000.0),
            (f"a.{name}.speedup_vs_numpy_rk4", r_np, 300.0),
        ):
            t = target(tname, value, goal)
            t["met"] = t["met"] and ok
            targets.append(t)
        targets.append(target(f"a.{name}.max_travel_error_m", max(err.values()), 1e-5, False))
    return {"rows": rows, "targets": targets, "raw": raw}
