"""The sampled closed loop: controller at `Ts` with zero-order hold, plant integrated by a
hand-inlined RK4 (the default) or by a diffrax solver.

The whole 5 s loop is one `lax.scan` over samples. Inside a sample the input is constant, and the
plant is advanced by `n_sub` fixed steps of the default `solver = "rk4"`, the classic RK4 written
out in `_advance` (the tableau of `avss_jax.model.rk4.RK4`, the same arithmetic, without diffrax's
per-step overhead). The other solvers run through diffrax: `n_sub` fixed steps of
`solver.step` called directly inside the scan (no per-interval `diffeqsolve` overhead) or, with
`adaptive=True`, one `diffeqsolve` per sample with a PID step-size controller (for stiff or
accuracy-critical runs). diffrax is imported only on those paths.

Failures are values, never exceptions, so a batch under `vmap` is never aborted: see `Status`.
After the first failure the state is frozen at its last finite value and `u = 0`.
"""

from __future__ import annotations

import enum

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._x64 import require_x64
from ..controllers import AbstractController, Measurement
from ..model.params import MAX_SAMPLES, ParameterError, PlantParams, _f, check_positive
from ..model.plant import travel, vector_field
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad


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
    "rk4": "RK4",  # inlined in `_advance` (same arithmetic)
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


class Solution(eqx.Module):
    """What `simulate` returns. Arrays are sampled at `t_k = k Ts` (before the step at `t_k`).

    - `t` (n,), `x` (n, 6), `y` (n,), `u` (n,) (held over `[t_k, t_k+Ts)`), `w` (n,), `y_ref` (n,);
    - `x_final` (6,): the state at `t_final`;
    - `status`: a `Status` code; `k_fail`: the first failing sample (or n);
    - `counters`: the controller's guard/saturation counts.
    """

    t: Float[Array, " n"]
    x: Float[Array, "n 6"]
    y: Float[Array, " n"]
    u: Float[Array, " n"]
    w: Float[Array, " n"]
    y_ref: Float[Array, " n"]
    x_final: Float[Array, " 6"]
    status: Int[Array, ""]
    k_fail: Int[Array, ""]
    counters: dict


def _term_and_solver(sim: Simulator):
    """The diffrax term of the plant and an instance of `sim.solver`'s class (imports diffrax)."""
    # diffrax (~0.9 s to import) loads only for the adaptive solvers, not at the CLI's start-up
    import diffrax

    if SOLVERS[sim.solver] == "RK4":
        from ..model.rk4 import RK4 as cls  # a diffrax solver: loads with diffrax, as above
    else:
        cls = getattr(diffrax, SOLVERS[sim.solver])
    return diffrax.ODETerm(vector_field), cls()


def _advance(sim: Simulator, x, t0, args):
    """Integrate the plant over one sample `[t0, t0 + Ts]` with the input held. Returns (x1, ok)."""
    t1 = t0 + sim.Ts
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
        return sol.ys[-1], sol.result == diffrax.RESULTS.successful
    h = sim.Ts / sim.n_sub
    if sim.solver == "rk4":
        # Hand-inlined classic RK4: the same arithmetic as diffrax's `RK4` tableau (stages
        # `k_i = dt f(t_i, y_i)`, the `c = 1` stage at `t1`, `y1 = y0 + sum b_i k_i` in order),
        # without diffrax's per-step stage `while_loop` and its stacked-stage buffers, which
        # dominate the cost of a 6-state step on the XLA CPU runtime.
        def rk4(i, x):
            ta = t0 + i * h
            tb = ta + h
            dt = tb - ta
            k1 = dt * vector_field(ta, x, args)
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

        if sim.n_sub == 1:
            return rk4(0, x), jnp.array(True)
        return jax.lax.fori_loop(0, sim.n_sub, rk4, x), jnp.array(True)
    term, solver = _term_and_solver(sim)
    state = solver.init(term, t0, t0 + h, x, args)

    def body(i, carry):
        x, state = carry
        ta = t0 + i * h
        x, _, _, state, _ = solver.step(term, ta, ta + h, x, args, state, made_jump=False)
        return x, state

    x, _ = jax.lax.fori_loop(0, sim.n_sub, body, (x, state))
    return x, jnp.array(True)


def simulate(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator | None = None,
    x0: Float[Array, " 6"] | None = None,
) -> Solution:
    """Run the sampled closed loop of eqs (6)-(16) under `road`, tracking `reference`.

    Pure and traceable: wrap in `eqx.filter_jit`, `eqx.filter_vmap` or `jax.grad` freely (use the
    jitted `simulate_jit` for repeated calls). Every numeric field of `plant`, `road`,
    `controller`, `reference` and `sim.travel_limit` is traced.

    **Arguments:**

    - `plant`: the true plant (`PlantParams`; use `plant.smoothed()` for gradients).
    - `road`: the disturbance `w(t)`.
    - `controller`: any `AbstractController`.
    - `reference`: the desired travel `y_ref(t)`.
    - `sim`: horizon, sample time, solver (default `Simulator()`: 5 s at 1 ms, RK4).
    - `x0`: initial state (default: at rest at the origin).

    **Returns:** a `Solution`.

    Needs float64 (`jax.config.update("jax_enable_x64", True)`): a one-line `RuntimeError` says
    so otherwise.
    """
    require_x64("simulate")
    sim = Simulator() if sim is None else sim
    x0 = jnp.zeros(6) if x0 is None else jnp.asarray(x0, dtype=float)
    body = loop_body(plant, road, controller, reference, sim)
    xs = scan_inputs(reference, sim)
    carry, outs = jax.lax.scan(body, initial_carry(plant, controller, sim, x0), xs)
    return to_solution(controller, road, sim, carry, outs, xs[1])


def loop_body(plant, road, controller, reference, sim):
    """The scan body of one sample `k` (shared with the checkpointed loop of `avss_jax.studies.tune`)."""
    plant = controller.acting_on(plant)  # the passive baseline's bypass

    def body(carry, kr):
        k, r = kr
        x, cstate, status, k_fail = carry
        t = k * sim.Ts
        y = travel(x)
        w = road(t)
        u, cstate_new = controller.step(cstate, t, Measurement(y=y, x=x, w=w), r)
        alive = status == Status.OK
        u_ok = jnp.isfinite(u)
        u_applied = jnp.where(alive & u_ok, u, 0.0)
        x_new, solver_ok = _advance(sim, x, t, (plant, road, u_applied))
        finite = jnp.all(jnp.isfinite(x_new))
        code = jnp.select(
            [~u_ok, ~solver_ok, ~finite, jnp.abs(travel(x_new)) > sim.travel_limit],
            [
                Status.CONTROLLER_FAILURE,
                Status.SOLVER_FAILURE,
                Status.NONFINITE,
                Status.TRAVEL_LIMIT,
            ],
            Status.OK,
        )
        fail_now = alive & (code != Status.OK)
        status_new = jnp.where(alive, code, status).astype(status.dtype)
        k_fail = jnp.where(fail_now, k.astype(k_fail.dtype), k_fail)
        # Freeze after the first failure; a non-finite state is never carried.
        keep = alive & finite & solver_ok & u_ok
        x_next = jnp.where(keep, x_new, x)
        cstate_next = controller.freeze(alive, cstate_new, cstate)  # constants are not frozen
        return (x_next, cstate_next, status_new, k_fail), (x, y, u_applied)

    return body


def scan_inputs(reference, sim):
    """The scan's per-sample inputs `(k, r(t_k))`: the reference is evaluated for all samples at
    once, outside the loop (as are `w` and `t` in `to_solution`), so the loop body only computes
    and stores what depends on the state."""
    k = jnp.arange(sim.n_steps)
    return k, jax.vmap(reference)(k * sim.Ts)


def initial_carry(plant, controller, sim, x0):
    n = sim.n_steps
    return (
        x0,
        controller.init(plant, sim.Ts),
        jnp.asarray(Status.OK, dtype=jnp.int32),
        jnp.asarray(n, dtype=jnp.int32),
    )


def to_solution(controller, road, sim, carry, outs, rs) -> Solution:
    """Pack the final carry, the per-sample outputs `(x, y, u)` and the reference samples `rs`
    into a `Solution` (`t` and `w` are computed here, for all samples at once)."""
    x_final, cfinal, status, k_fail = carry
    xs, ys, us = outs
    t = jnp.arange(sim.n_steps) * sim.Ts
    return Solution(
        t=t,
        x=xs,
        y=ys,
        u=us,
        w=jax.vmap(road)(t),
        y_ref=rs,
        x_final=x_final,
        status=status,
        k_fail=k_fail,
        counters=controller.counters(cfinal),
    )


simulate_jit = eqx.filter_jit(simulate)
