"""The closed loop's settings (`Simulator`, the `[sim]` section), its per-run status codes, and
the plant's advance over one sample with the input held.

The default `solver = "rk4"` is the classic RK4 written out in `advance` (the tableau of
`avss_jax.model.rk4.RK4`, the same arithmetic, without diffrax's per-step overhead). The other
solvers run through diffrax: `n_sub` fixed steps of `solver.step`, or, with `adaptive=True`, one
`diffeqsolve` per sample with a PID step-size controller. diffrax is imported only on those paths.
`advance` is elementwise over the state's components, so it runs on one state `(6,)` or on a
component-major batch `(6, B)` alike (the default RK4).
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..model.params import MAX_SAMPLES, ParameterError, _f, check_positive
from ..model.plant import vector_field


class Status(enum.IntEnum):
    """Per-run status codes (first failure wins)."""

    OK = 0
    NONFINITE = 1  # the plant state became NaN/inf
    SOLVER_FAILURE = 2  # the adaptive solver did not reach the end of a sample
    TRAVEL_LIMIT = 3  # |y| exceeded `travel_limit`
    CONTROLLER_FAILURE = 4  # the controller returned a non-finite input (e.g. singular FBL)


STATUS_NAMES = {s.value: s.name.lower() for s in Status}


# Solver name -> its diffrax class, by name: diffrax (slow to import) is imported on first use,
# by the adaptive path and the fixed-step solvers other than the inlined default `rk4`.
SOLVERS = {
    "euler": "Euler",
    "heun": "Heun",
    "midpoint": "Midpoint",
    "ralston": "Ralston",
    "rk4": "RK4",  # inlined in `advance` (same arithmetic)
    "rk4_diffrax": "RK4",  # the same tableau through diffrax's solver.step, for checking
    "tsit5": "Tsit5",
    "dopri5": "Dopri5",
    "dopri8": "Dopri8",
    "kvaerno5": "Kvaerno5",
}
ADAPTIVE_ONLY = ("kvaerno5",)


# Bounds on what a run may ask for, each stated once. A trajectory holds about
# 11 float64 values per sample (x, y, u, w, y_ref, t): 1e6 samples are ~88 MB per controller.
MAX_N_SUB = 1000  # solver steps per sample
MAX_SOLVER_STEPS = 100_000_000  # samples x n_sub, minutes of RK4 for one trajectory


class Simulator(eqx.Module):
    """Settings of a closed-loop run (the `[sim]` config section).

    - `t_final` (s), `Ts` (s): horizon and controller sample time; `n_steps = round(t_final/Ts)`
      samples at `t_k = k Ts`, `k = 0 .. n_steps - 1`. Static (they set array shapes).
    - `solver`: a name in `SOLVERS`. Default `rk4` with `n_sub = 1` step per 1 ms sample,
      chosen by measurement (docs/model.md#simulator, `benchmarks/`): it is 4th order, stable for the 61 Hz
      hydraulic mode at this step (|h lambda| = 0.39), and its travel error against a converged
      adaptive solve is below 1e-6 m on the paper scenarios at the lowest cost per trajectory.
    - `adaptive`, `rtol`, `atol`: use one adaptive `diffeqsolve` per sample instead.
    - `travel_limit` (m): runs whose `|y|` exceeds it are flagged (traced; default 0.1 m, the
      paper's 10 cm maximum suspension travel).
    """

    t_final: float = eqx.field(static=True, default=5.0)
    Ts: float = eqx.field(static=True, default=1e-3)
    solver: str = eqx.field(static=True, default="rk4")
    n_sub: int = eqx.field(static=True, default=1)
    adaptive: bool = eqx.field(static=True, default=False)
    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-10)
    max_steps: int = eqx.field(static=True, default=4096, metadata={"config": False})
    travel_limit: Float[Array, ""] = eqx.field(converter=_f, default=0.1)

    def __check_init__(self):
        def bad(field, msg):
            raise ParameterError(field, f"Simulator.{field} {msg}")

        if not self.Ts > 0:
            bad("Ts", f"must be > 0, got {self.Ts}")
        if not self.t_final >= self.Ts:
            bad("t_final", f"must be >= sim.Ts, got {self.t_final}")
        if self.solver not in SOLVERS:
            bad("solver", f"must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.solver in ADAPTIVE_ONLY and not self.adaptive:
            bad("solver", f"{self.solver} needs sim.adaptive = true")
        if self.n_sub < 1:
            bad("n_sub", f"must be >= 1, got {self.n_sub}")
        if self.n_sub > MAX_N_SUB:
            bad("n_sub", f"at most {MAX_N_SUB} solver steps per sample, got {self.n_sub}")
        n = self.t_final / self.Ts
        if not n <= MAX_SAMPLES:
            bad(
                "t_final",
                f"sim.t_final / sim.Ts = {self.t_final:g} s / {self.Ts:g} s = {n:.3g} samples, more "
                f"than the maximum {MAX_SAMPLES} (~{MAX_SAMPLES * 88 // 10**6} MB per trajectory)",
            )
        if round(n) * self.n_sub > MAX_SOLVER_STEPS:
            bad(
                "n_sub",
                f"{round(n)} samples x {self.n_sub} = {round(n) * self.n_sub:.3g} solver steps, more "
                f"than the maximum {MAX_SOLVER_STEPS:.0e}",
            )
        for k in ("rtol", "atol"):
            if not getattr(self, k) > 0:
                bad(k, f"must be > 0, got {getattr(self, k)}")
        check_positive(self, ("travel_limit",))

    @property
    def n_steps(self) -> int:
        return int(round(self.t_final / self.Ts))


def _term_and_solver(sim: Simulator):
    """The diffrax term of the plant and an instance of `sim.solver`'s class (imports diffrax)."""
    # diffrax (~0.9 s to import) loads only for the adaptive solvers, not at the CLI's start-up
    import diffrax

    if SOLVERS[sim.solver] == "RK4":
        from ..model.rk4 import RK4 as cls  # a diffrax solver: loads with diffrax, as above
    else:
        cls = getattr(diffrax, SOLVERS[sim.solver])
    return diffrax.ODETerm(vector_field), cls()


def advance(sim: Simulator, x, t0, args):
    """Integrate the plant over one sample `[t0, t0 + Ts]` with the input held.

    **Arguments:** `sim`; `x`, the state `(6,)` or, for the default RK4, a component-major batch
    `(6, B)`; `t0`; `args = (plant, road, u)` of `vector_field` (`road` any callable of `t`).

    **Returns:** `(x1, ok, dx0)`: `ok` false where the adaptive solver did not reach `t0 + Ts`;
    `dx0 = vector_field(t0, x, args)`, the derivative at the start (RK4's first stage, so free
    for the default solver; the loop's online metrics read the body acceleration from it).
    """
    t1 = t0 + sim.Ts
    dx0 = vector_field(t0, x, args)
    if sim.adaptive:
        import diffrax  # only for the adaptive solvers (`_term_and_solver`)

        term, solver = _term_and_solver(sim)
        controller = diffrax.PIDController(rtol=sim.rtol, atol=sim.atol)
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0,
            t1,
            sim.Ts / sim.n_sub,
            x,
            args,
            stepsize_controller=controller,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=sim.max_steps,
            throw=False,
        )
        return sol.ys[-1], sol.result == diffrax.RESULTS.successful, dx0
    h = sim.Ts / sim.n_sub
    if sim.solver == "rk4":
        # Hand-inlined classic RK4: the same arithmetic as diffrax's `RK4` tableau (stages
        # `k_i = dt f(t_i, y_i)`, the `c = 1` stage at `t1`, `y1 = y0 + sum b_i k_i` in order),
        # without diffrax's per-step stage `while_loop` and its stacked-stage buffers, which
        # dominate the cost of a 6-state step on the XLA CPU runtime.
        def rk4(i, x, f1=None):
            ta = t0 + i * h
            tb = ta + h
            dt = tb - ta
            k1 = dt * (vector_field(ta, x, args) if f1 is None else f1)
            k2 = dt * vector_field(ta + 0.5 * dt, x + 0.5 * k1, args)
            k3 = dt * vector_field(ta + 0.5 * dt, x + 0.5 * k2, args)
            k4 = dt * vector_field(tb, x + k3, args)
            # Component by component, then one stack (as in `vector_field`): under `vmap` XLA
            # then keeps this combination in the stages' component-major layout, which
            # vectorises over the batch (a whole-array combination does not).
            return jnp.stack(
                [
                    x[i] + (k1[i] * (1 / 6) + k2[i] * (1 / 3) + k3[i] * (1 / 3) + k4[i] * (1 / 6))
                    for i in range(6)
                ]
            )

        x = rk4(0, x, dx0)  # t0 + 0 h == t0: the first stage is dx0
        if sim.n_sub > 1:
            x = jax.lax.fori_loop(1, sim.n_sub, rk4, x)
        return x, jnp.array(True), dx0
    term, solver = _term_and_solver(sim)
    state = solver.init(term, t0, t0 + h, x, args)

    def body(i, carry):
        x, state = carry
        ta = t0 + i * h
        x, _, _, state, _ = solver.step(term, ta, ta + h, x, args, state, made_jump=False)
        return x, state

    x, _ = jax.lax.fori_loop(0, sim.n_sub, body, (x, state))
    return x, jnp.array(True), dx0
