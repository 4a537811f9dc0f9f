"""The expert's alternative: the same closed loop hand-written with Numba.

The loop of `avss_jax.sim.simulate` with its defaults, written the way someone who knows Numba would:
six scalar locals for the state, RK4 with one step per 1 ms sample on the exact plant (eps = 0),
the controller at the sample instant with zero-order hold, the statuses and the freeze after a
failure, and J of eq (17) accumulated on the fly (no trajectory stored). The arithmetic follows
`avss_jax.model.plant.vector_field` and `simulate._advance` operation by operation (the same order of
additions and products, `dt = (t + h) - t`, `1/6`, `1/3` as constants), so J agrees with the JAX
run to rounding, amplified by the loop (checked in `bench_numba`).

- `pid_one` / `fbl_one`: one trajectory (`@njit`);
- `pid_batch` / `fbl_batch`: one trajectory per sprung mass, `@njit(parallel=True)` with
  `prange` over the batch (every core Numba's thread pool has).

The FBL's Lie derivatives `Lf^k h` (k <= 4) and `Lg Lf^3 h` of the smoothed design model are a
port of their **closed form** (derived by hand below, no finite differences): `avss_jax`
computes them by nested `jax.jvp`, so they agree to rounding, not bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Plant parameter vector: the `PlantParams` fields in this order.
FIELDS = (
    "ms",
    "mu",
    "ks_lin",
    "ks_nl",
    "kt",
    "bs_lin",
    "bs_nl",
    "bs_sym",
    "alpha",
    "beta",
    "gamma",
    "A",
    "Ps",
    "tau",
    "Kv",
    "u_max",
    "x6_max",
    "eps_v",
    "eps_x6",
    "eps_p",
)
MS, MU, KS_LIN, KS_NL, KT, BS_LIN, BS_NL, BS_SYM, ALPHA, BETA, GAMMA, A_, PS, TAU, KV = range(15)
U_MAX, X6_MAX, EPS_V, EPS_X6, EPS_P = range(15, 20)

_C6 = 1 / 6
_C3 = 1 / 3
_TWO_PI = 2 * math.pi


def plant_vector(p) -> np.ndarray:
    return np.array([float(getattr(p, f)) for f in FIELDS])


@njit(inline="always")
def _sabs(v, eps):
    s = v * v + eps * eps
    return (math.sqrt(s) if s > 0 else 0.0) - eps


@njit(inline="always")
def _ssqrt(v, eps):
    s = v * v + eps * eps
    return v / math.sqrt(math.sqrt(s)) if s > 0 else 0.0


@njit(inline="always")
def _sign(v):
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


@njit(inline="always")
def _bump(t, road):
    a, V, lam, t_start = road[0], road[1], road[2], road[3]
    s = t - t_start
    if s >= 0 and s <= lam / V:
        return 0.5 * a * (1 - math.cos(_TWO_PI * V * s / lam))
    return 0.0


@njit(inline="always")
def _vf(t, x1, x2, x3, x4, x5, x6, u, P, road):
    """`avss_jax.model.plant.vector_field`, exact plant, term by term."""
    d = x2 - x1
    v = x4 - x3
    spring = P[KS_LIN] * d + P[KS_NL] * (d * (d * d))
    damper = P[BS_LIN] * v - P[BS_SYM] * _sabs(v, P[EPS_V]) + P[BS_NL] * _ssqrt(v, P[EPS_V])
    susp = spring + damper
    act = P[A_] * x5
    if P[EPS_X6] > 0:
        sg = math.tanh(x6 / P[EPS_X6])
    else:
        sg = _sign(x6)
    phi = _ssqrt(P[PS] - sg * x5, P[EPS_P])
    w = _bump(t, road)
    spool = min(max(P[KV] * u, -P[X6_MAX]), P[X6_MAX])
    f3 = (susp + act) / P[MS]
    f4 = (-susp - act - P[KT] * x2) / P[MU] + P[KT] * w / P[MU]
    f5 = P[GAMMA] * phi * x6 - P[BETA] * x5 - P[ALPHA] * P[A_] * (x3 - x4)
    f6 = -x6 / P[TAU] + spool / P[TAU]
    return x3, x4, f3, f4, f5, f6


@njit(inline="always")
def _rk4(t, x1, x2, x3, x4, x5, x6, u, P, road, Ts):
    tb = t + Ts
    dt = tb - t
    h2 = 0.5 * dt
    a1, a2, a3, a4, a5, a6 = _vf(t, x1, x2, x3, x4, x5, x6, u, P, road)
    a1, a2, a3, a4, a5, a6 = dt * a1, dt * a2, dt * a3, dt * a4, dt * a5, dt * a6
    b1, b2, b3, b4, b5, b6 = _vf(
        t + h2,
        x1 + 0.5 * a1,
        x2 + 0.5 * a2,
        x3 + 0.5 * a3,
        x4 + 0.5 * a4,
        x5 + 0.5 * a5,
        x6 + 0.5 * a6,
        u,
        P,
        road,
    )
    b1, b2, b3, b4, b5, b6 = dt * b1, dt * b2, dt * b3, dt * b4, dt * b5, dt * b6
    c1, c2, c3, c4, c5, c6 = _vf(
        t + h2,
        x1 + 0.5 * b1,
        x2 + 0.5 * b2,
        x3 + 0.5 * b3,
        x4 + 0.5 * b4,
        x5 + 0.5 * b5,
        x6 + 0.5 * b6,
        u,
        P,
        road,
    )
    c1, c2, c3, c4, c5, c6 = dt * c1, dt * c2, dt * c3, dt * c4, dt * c5, dt * c6
    d1, d2, d3, d4, d5, d6 = _vf(tb, x1 + c1, x2 + c2, x3 + c3, x4 + c4, x5 + c5, x6 + c6, u, P, road)
    d1, d2, d3, d4, d5, d6 = dt * d1, dt * d2, dt * d3, dt * d4, dt * d5, dt * d6
    return (
        x1 + (a1 * _C6 + b1 * _C3 + c1 * _C3 + d1 * _C6),
        x2 + (a2 * _C6 + b2 * _C3 + c2 * _C3 + d2 * _C6),
        x3 + (a3 * _C6 + b3 * _C3 + c3 * _C3 + d3 * _C6),
        x4 + (a4 * _C6 + b4 * _C3 + c4 * _C3 + d4 * _C6),
        x5 + (a5 * _C6 + b5 * _C3 + c5 * _C3 + d5 * _C6),
        x6 + (a6 * _C6 + b6 * _C3 + c6 * _C3 + d6 * _C6),
    )


@njit(inline="always")
def _finite6(x1, x2, x3, x4, x5, x6):
    return (
        math.isfinite(x1)
        and math.isfinite(x2)
        and math.isfinite(x3)
        and math.isfinite(x4)
        and math.isfinite(x5)
        and math.isfinite(x6)
    )


# ------------------------------------------------------------------------------------------ PID


@njit
def pid_one(P, road, C, r, Ts, y_max, travel_limit):
    """One PID run (`avss_jax.controllers.pid.PID`, saturating). `C = [Kp, Ti, Td, alpha, u_max,
    direction]`, `r` the reference at every sample. **Returns:** `(J, status, k_fail)`."""
    Kp, Ti, Td, al, u_max, direction = C[0], C[1], C[2], C[3], C[4], C[5]
    n = r.shape[0]
    x1 = x2 = x3 = x4 = x5 = x6 = 0.0
    e_prev = ef_prev = integ = 0.0
    status = 0
    k_fail = n
    acc = 0.0
    count = 0
    for k in range(n):
        t = k * Ts
        y = x2 - x1
        alive = status == 0
        # controller (frozen after a failure)
        e = r[k] - y
        c = 2 * Td / Ts
        ef = ((1 + c) * e + (1 - c) * e_prev - (1 - al * c) * ef_prev) / (1 + al * c)
        I_new = integ + Ts / (2 * Ti) * (ef + ef_prev)
        u_raw = direction * Kp * (ef + I_new)
        u = min(max(u_raw, -u_max), u_max)
        if abs(u_raw) > u_max and _sign(u_raw) == _sign(direction * ef):
            I_new = integ
        u_ok = math.isfinite(u)
        ua = u if (alive and u_ok) else 0.0
        n1, n2, n3, n4, n5, n6 = _rk4(t, x1, x2, x3, x4, x5, x6, ua, P, road, Ts)
        finite = _finite6(n1, n2, n3, n4, n5, n6)
        code = 0
        if not u_ok:
            code = 4
        elif not finite:
            code = 1
        elif abs(n2 - n1) > travel_limit:
            code = 3
        if alive:
            if code != 0:
                k_fail = k
            else:
                q = (y - r[k]) / y_max
                s = ua / P[U_MAX]
                acc += q * q + s * s
                count += 1
            status = code
            e_prev, ef_prev, integ = e, ef, I_new
            if finite and u_ok:
                x1, x2, x3, x4, x5, x6 = n1, n2, n3, n4, n5, n6
    return (acc / count if count > 0 else np.nan), status, k_fail


@njit(parallel=True)
def pid_batch(P, ms, road, C, r, Ts, y_max, travel_limit):
    """`pid_one` for every sprung mass in `ms`, in parallel (`prange`)."""
    B = ms.shape[0]
    J = np.empty(B)
    st = np.empty(B, np.int64)
    for i in prange(B):
        Pi = P.copy()
        Pi[MS] = ms[i]
        J[i], st[i], _ = pid_one(Pi, road, C, r, Ts, y_max, travel_limit)
    return J, st


# ------------------------------------------------------------------------------------------ FBL


@njit(inline="always")
def _lie(x1, x2, x3, x4, x5, x6, M):
    """`[Lf^0..4 h]` and `Lg Lf^3 h` of the smoothed design model `M` in closed form.

    With `d = x2 - x1`, `v = x4 - x3`, `F = susp(d, v) + A x5`, `c = 1/mu + 1/ms`:
    `L0 = d`, `L1 = v`, `L2 = -c F - kt x2 / mu`, `L3 = -c (F_d v + F_v L2 + A f5) - kt x4 / mu`,
    `L4 = -c (F_dd v^2 + F_d L2 + F_vv L2^2 + F_v L3 + A f5') - kt f4 / mu`, `f5' = grad f5 . f`,
    and `Lg Lf^3 h = -c A (d f5 / d x6) Kv / tau`.
    """
    ev, ex, ep = M[EPS_V], M[EPS_X6], M[EPS_P]
    c = 1.0 / M[MU] + 1.0 / M[MS]
    d = x2 - x1
    v = x4 - x3
    s = v * v + ev * ev
    rs = math.sqrt(s)
    q = 1.0 / math.sqrt(rs)  # s^(-1/4)
    sa = rs - ev
    sa1 = v / rs
    sa2 = ev * ev / (s * rs)
    ss = v * q
    ss1 = q / s * (0.5 * v * v + ev * ev)
    ss2 = v * q / (s * s) * (-0.25 * v * v - 1.5 * ev * ev)
    F = M[KS_LIN] * d + M[KS_NL] * d * d * d + M[BS_LIN] * v - M[BS_SYM] * sa + M[BS_NL] * ss + M[A_] * x5
    Fd = M[KS_LIN] + 3 * M[KS_NL] * d * d
    Fdd = 6 * M[KS_NL] * d
    Fv = M[BS_LIN] - M[BS_SYM] * sa1 + M[BS_NL] * ss1
    Fvv = -M[BS_SYM] * sa2 + M[BS_NL] * ss2
    th = math.tanh(x6 / ex)
    z = M[PS] - th * x5
    sz = z * z + ep * ep
    qz = 1.0 / math.sqrt(math.sqrt(sz))
    phi = z * qz
    phi1 = qz / sz * (0.5 * z * z + ep * ep)  # d phi / d z
    dphi5 = -th * phi1
    dphi6 = -(1 - th * th) / ex * x5 * phi1
    f3 = F / M[MS]
    f4 = (-F - M[KT] * x2) / M[MU]
    f5 = M[GAMMA] * phi * x6 - M[BETA] * x5 - M[ALPHA] * M[A_] * (x3 - x4)
    f6 = -x6 / M[TAU]
    df5_6 = M[GAMMA] * (phi + x6 * dphi6)
    f5d = M[GAMMA] * x6 * dphi5 * f5 + df5_6 * f6 - M[BETA] * f5 - M[ALPHA] * M[A_] * (f3 - f4)
    L2 = -c * F - M[KT] * x2 / M[MU]
    L3 = -c * (Fd * v + Fv * L2 + M[A_] * f5) - M[KT] * x4 / M[MU]
    L4 = -c * (Fdd * v * v + Fd * L2 + Fvv * L2 * L2 + Fv * L3 + M[A_] * f5d) - M[KT] * f4 / M[MU]
    g = -c * M[A_] * df5_6 * M[KV] / M[TAU]
    return d, v, L2, L3, L4, g


@njit
def fbl_one(P, M, road, K, Ar, Ad, Bd, r, Ts, y_max, travel_limit):
    """One FBL run (`avss_jax.controllers.fbl.FBL`, hard guards, no road feed-forward).
    `M`: the design model's parameter vector (smoothed); `K = [a3, a2, a1, a0, g_floor, u_max]`;
    `Ar`: row 3 of the prefilter's `A` and `B[3]` (5 values); `Ad`, `Bd`: its ZOH matrices.
    **Returns:** `(J, status, k_fail)`."""
    n = r.shape[0]
    x1 = x2 = x3 = x4 = x5 = x6 = 0.0
    z0 = z1 = z2 = z3 = 0.0
    g0 = _lie(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, M)[5]
    floor = K[4] * abs(g0)
    u_max = K[5]
    status = 0
    k_fail = n
    acc = 0.0
    count = 0
    for k in range(n):
        t = k * Ts
        y = x2 - x1
        alive = status == 0
        rk = r[k]
        r4 = Ar[0] * z0 + Ar[1] * z1 + Ar[2] * z2 + Ar[3] * z3 + Ar[4] * rk
        L0, L1, L2, L3, L4, g = _lie(x1, x2, x3, x4, x5, x6, M)
        nu = r4 - K[0] * (L3 - z3) - K[1] * (L2 - z2) - K[2] * (L1 - z1) - K[3] * (L0 - z0)
        sign = 1.0 if g >= 0 else -1.0
        g_used = sign * floor if abs(g) < floor else g
        u_raw = np.nan if g_used == 0 else (nu - L4) / g_used
        u = min(max(u_raw, -u_max), u_max)
        u_ok = math.isfinite(u)
        ua = u if (alive and u_ok) else 0.0
        n1, n2, n3, n4, n5, n6 = _rk4(t, x1, x2, x3, x4, x5, x6, ua, P, road, Ts)
        finite = _finite6(n1, n2, n3, n4, n5, n6)
        code = 0
        if not u_ok:
            code = 4
        elif not finite:
            code = 1
        elif abs(n2 - n1) > travel_limit:
            code = 3
        if alive:
            if code != 0:
                k_fail = k
            else:
                q = (y - rk) / y_max
                s = ua / P[U_MAX]
                acc += q * q + s * s
                count += 1
            status = code
            z0, z1, z2, z3 = (
                Ad[0, 0] * z0 + Ad[0, 1] * z1 + Ad[0, 2] * z2 + Ad[0, 3] * z3 + Bd[0] * rk,
                Ad[1, 0] * z0 + Ad[1, 1] * z1 + Ad[1, 2] * z2 + Ad[1, 3] * z3 + Bd[1] * rk,
                Ad[2, 0] * z0 + Ad[2, 1] * z1 + Ad[2, 2] * z2 + Ad[2, 3] * z3 + Bd[2] * rk,
                Ad[3, 0] * z0 + Ad[3, 1] * z1 + Ad[3, 2] * z2 + Ad[3, 3] * z3 + Bd[3] * rk,
            )
            if finite and u_ok:
                x1, x2, x3, x4, x5, x6 = n1, n2, n3, n4, n5, n6
    return (acc / count if count > 0 else np.nan), status, k_fail


@njit(parallel=True)
def fbl_batch(P, M, ms, road, K, Ar, Ad, Bd, r, Ts, y_max, travel_limit):
    """`fbl_one` for every sprung mass in `ms` (plant and design model), in parallel."""
    B = ms.shape[0]
    J = np.empty(B)
    st = np.empty(B, np.int64)
    for i in prange(B):
        Pi = P.copy()
        Pi[MS] = ms[i]
        Mi = M.copy()
        Mi[MS] = ms[i]
        J[i], st[i], _ = fbl_one(Pi, Mi, road, K, Ar, Ad, Bd, r, Ts, y_max, travel_limit)
    return J, st


# ----------------------------------------------------------------------------- from the JAX side


class Peer:
    """The Numba loops called with the arguments of a JAX scenario: `plant`, `road`, the
    reference `ref` sampled on `sim`'s grid, and the `pid` and `fbl` controllers (their gains,
    prefilter matrices at `sim.Ts`, design model). `one(name, road)`: one trajectory's
    `(J, status, k_fail)`; `batch(name, ms, road)`: `(J, status)` per sprung mass."""

    def __init__(self, plant, road, ref, sim, pid, fbl):
        import jax
        import jax.numpy as jnp

        self.Ts, self.road_ = sim.Ts, road
        self.r = np.asarray(jax.vmap(ref)(jnp.arange(sim.n_steps) * sim.Ts))
        self.P, self.M = plant_vector(plant), plant_vector(fbl.model)
        fields = ("Kp", "Ti", "Td", "alpha", "u_max", "direction")
        self.C = np.array([float(getattr(pid, f)) for f in fields])
        A, Bv, self.Ad, self.Bd = (np.asarray(m) for m in fbl.prefilter.matrices(sim.Ts))
        self.K = np.concatenate([np.asarray(fbl.coeffs), [float(fbl.g_floor), float(fbl.u_max)]])
        self.Ar = np.concatenate([A[3], [Bv[3]]])

    @staticmethod
    def road_vector(rd) -> np.ndarray:
        return np.array([float(rd.a), float(rd.V), float(rd.lam), float(rd.t_start)])

    def one(self, name, rd=None):
        R = self.road_vector(self.road_ if rd is None else rd)
        if name == "pid":
            return pid_one(self.P, R, self.C, self.r, self.Ts, 0.1, 0.1)
        return fbl_one(self.P, self.M, R, self.K, self.Ar, self.Ad, self.Bd, self.r, self.Ts, 0.1, 0.1)

    def batch(self, name, ms, rd=None):
        R = self.road_vector(self.road_ if rd is None else rd)
        if name == "pid":
            return pid_batch(self.P, ms, R, self.C, self.r, self.Ts, 0.1, 0.1)
        args = (self.K, self.Ar, self.Ad, self.Bd, self.r, self.Ts, 0.1, 0.1)
        return fbl_batch(self.P, self.M, ms, R, *args)
