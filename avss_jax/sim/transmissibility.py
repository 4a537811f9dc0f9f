"""Transmissibility of the sampled closed loop from road to body acceleration, travel and tyre
load, by autodiff linearisation, and the small-amplitude sine runs that check it.

**Linearisation.** At the operating point (the origin at rest, `u = 0`, `w = 0`, reference 0)
`jax.jacfwd` gives the plant's `dx/dt = A x + B u + E w` (eqs (6)-(16)) and the controller's
sampled step `u_k = Kx x_k + Kc c_k + Kw w_k`, `c_{k+1} = Mx x_k + Mc c_k + Mw w_k` (its state `c`
flattened). With `u` held over each sample (zero-order hold) and `w = W exp(j omega t)`, one
sample maps exactly to `x_{k+1} = Phi x_k + Gamma u_k + E_d(omega) W exp(j omega t_k)` with
`Phi = exp(A Ts)`, `Gamma = int_0^Ts exp(A s) ds B` and
`E_d = (j omega I - A)^-1 (exp(j omega Ts) I - Phi) E`. The steady state `x_k = X exp(j omega t_k)`
solves one complex linear system per frequency; the outputs are the samples of `body_acc`
(`dx3/dt`), `travel` and `tyre_load` (`-kt (x2 - w)`) of `plant.outputs`. This is the sampled
loop's response at the sample instants (what `simulate` records), not a continuous
approximation of the controller.

**Which plant.** The exact damper `bs_nl sgn(v) sqrt|v|` has an infinite slope at `v = 0`, so the
exact plant has no small-signal linearisation: its small-amplitude response depends on the
amplitude at every amplitude. The transmissibility is that of the smooth plant
(`docs/model.md#smoothing`, `PlantParams.smoothed()`, `eps_v` = 1 mm/s: a damper slope of
`bs_lin + bs_nl / sqrt(eps_v)` = 13.3 kN s/m at rest), and the check runs the same smooth
nonlinear plant at road amplitudes whose strut velocities stay well below `eps_v`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ..controllers import AbstractController, Measurement
from ..model.params import PlantParams
from ..model.plant import outputs, travel, vector_field
from ..model.reference import StepSequence
from ..model.roads import Flat, Sine
from .simulate import simulate_jit
from .simulator import Simulator

OUTPUTS = ("body_acc", "travel", "tyre_load")


def linear_loop(plant: PlantParams, controller: AbstractController, Ts: float) -> dict[str, np.ndarray]:
    """The Jacobians of the module docstring at the origin: `A, B, E` of the plant the controller
    runs (`controller.acting_on`), and `Kx, Kc, Kw, Mx, Mc, Mw` of its sampled step. A controller
    with road preview (`preview()`) reads the road ahead, which this one-sample model has not:
    refused with a `ValueError`."""
    if controller.preview():
        raise ValueError(f"{type(controller).__name__} reads the road ahead: no one-sample linear loop")
    plant = controller.acting_on(plant)
    x0 = jnp.zeros(6)
    A = jax.jacfwd(lambda x: vector_field(0.0, x, (plant, Flat(), 0.0)))(x0)
    B = jax.jacfwd(lambda u: vector_field(0.0, x0, (plant, Flat(), u)))(jnp.zeros(()))
    E = jnp.zeros(6).at[3].set(plant.kt / plant.mu)  # eq (10)
    c0, unravel = ravel_pytree(controller.init(plant, Ts))

    def step(c, x, w):
        u, c1 = controller.step(unravel(c), 0.0, Measurement(y=travel(x), x=x, w=w), jnp.zeros(()))
        return u, ravel_pytree(c1)[0]

    w0 = jnp.zeros(())
    (Kc, Kx, Kw), (Mc, Mx, Mw) = jax.jacfwd(step, argnums=(0, 1, 2))(c0, x0, w0)
    out = dict(A=A, B=B, E=E, Kx=Kx, Kc=Kc, Kw=Kw, Mx=Mx, Mc=Mc, Mw=Mw)
    return {k: np.asarray(v, dtype=float) for k, v in out.items()} | {"kt": float(plant.kt)}


def transmissibility(
    plant: PlantParams, controller: AbstractController, f: Float[Array, " n"], Ts: float = 1e-3
) -> dict[str, np.ndarray]:
    """Complex frequency responses from road height `w` (m) to the sampled `body_acc` (m/s^2 per
    m), `travel` (m/m) and `tyre_load` (N/m), at frequencies `f` (Hz), plus the closed-loop
    eigenvalues of the sampled loop (`eig_z`, per sample). Module docstring."""
    L = linear_loop(plant, controller, Ts)
    A, B, E = L["A"], L["B"], L["E"]
    n, m = 6, L["Mc"].shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A * Ts, B * Ts
    em = scipy.linalg.expm(M)
    Phi, Gam = em[:n, :n], em[:n, n]
    Acl = np.block([[Phi + np.outer(Gam, L["Kx"]), np.outer(Gam, L["Kc"])], [L["Mx"], L["Mc"]]])
    res = {k: [] for k in OUTPUTS}
    for fi in np.asarray(f, dtype=float):
        om = 2 * np.pi * fi
        z = np.exp(1j * om * Ts)
        Ed = np.linalg.solve(1j * om * np.eye(n) - A, (z * np.eye(n) - Phi) @ E)
        rhs = np.concatenate([Gam * L["Kw"] + Ed, L["Mw"]])
        X = np.linalg.solve(z * np.eye(n + m) - Acl, rhs)
        x, c = X[:n], X[n:]
        u = L["Kx"] @ x + L["Kc"] @ c + L["Kw"]
        res["body_acc"].append(A[2] @ x + B[2] * u)
        res["travel"].append(x[1] - x[0])
        res["tyre_load"].append(-L["kt"] * (x[1] - 1.0))
    out = {k: np.asarray(v) for k, v in res.items()}
    out["eig_z"] = np.linalg.eigvals(Acl)
    return out


def sine_response(
    plant: PlantParams,
    controller: AbstractController,
    f: float,
    amplitude: float,
    Ts: float = 1e-3,
    t_final: float = 4.0,
    t_settle: float = 2.5,
) -> dict[str, complex]:
    """One run of the nonlinear loop (`simulate`) under the road `amplitude sin(2 pi f t)` with
    the reference at 0; each output's complex amplitude over `amplitude` at `f`, fitted by least
    squares to the samples after `t_settle` (use a whole number of periods). Same keys as
    `transmissibility`."""

    sim = Simulator(t_final=t_final, Ts=Ts)
    sol = simulate_jit(plant, Sine(amplitude, f), controller, StepSequence([0.0], [0.0]), sim)
    t = np.asarray(sol.t)
    keep = t >= t_settle
    basis = np.stack(
        [np.sin(2 * np.pi * f * t[keep]), np.cos(2 * np.pi * f * t[keep]), np.ones(keep.sum())], 1
    )
    out = outputs(sol.x, sol.w, controller.acting_on(plant))
    res = {}
    for k in OUTPUTS:
        (s, c, _), *_ = np.linalg.lstsq(basis, np.asarray(out[k])[keep], rcond=None)
        res[k] = complex(s, c) / amplitude  # a sin + b cos = Im((a + j b) e^{j wt})
    res["status"] = int(sol.status)
    return res
