"""The closed loop for batches: metrics computed online, no trajectory stored.

`simulate` returns the whole trajectory (`x`, `y`, `u` at every sample) and `compute_metrics`
reduces it afterwards; under `vmap` over a batch that is 8 stores per trajectory and sample, and
the loop state is a `(B, 6)` array whose RK4 update XLA writes through a strided layout (the
largest kernel of the vmapped loop in the profile). This module runs the same sampled loop (the
same controller call, the inlined RK4 of `simulate._advance` with `n_sub = 1`, the same statuses
and freeze after a failure) and accumulates the metrics in the scan carry (sums and maxima over
the valid samples), so the loop stores nothing per sample:

- `loop_metrics`: one scenario (vmappable);
- `batch_metrics`: a batch with the state laid out component-major, `(6, B)`, each component
  contiguous over the batch; only the controller step (and a batched road) is `vmap`-ed inside
  the loop body, and each step's failure check is resolved at the start of the next iteration
  (software-pipelined, so the RK4 result is computed once). The batch path of `benchmarks/`.

They return the subset of `compute_metrics` that is a sum or a maximum over samples
(`J_KEYS`, or `FULL_KEYS` with `full=True`). The per-step metrics (rise time, overshoot,
steady-state error) need each step's window of the trajectory and are not computed here; use
`evaluate` for them. The values equal `simulate` + `compute_metrics` to rounding where the loop
is not chaotic (the sums are sequential here, pairwise there): `tests/test_batch_loop.py`.
`avss run`, `avss sweep` and the tuner keep `simulate`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._x64 import require_x64
from ..controllers import AbstractController, Measurement
from ..model.params import PlantParams
from ..model.plant import _drift_terms, _forces, spool_command
from ..model.reference import StepSequence
from ..model.roads import AbstractRoad
from .metrics import MetricSettings
from .simulate import Simulator, Status, _advance

__all__ = ["loop_metrics", "batch_metrics", "batch_axes", "J_KEYS", "FULL_KEYS"]

J_KEYS = ("J", "J_partial", "status", "k_fail")
MAX_KEYS = ("u_peak", "acc_peak", "y_peak", "load_peak")  # the carry's maxima and sums (`full`)
SUM_KEYS = ("u2", "acc2", "defl2")
FULL_KEYS = J_KEYS + (
    "control_peak_pct",
    "control_rms",
    "body_acc_rms",
    "body_acc_peak",
    "travel_max",
    "tyre_deflection_rms",
    "tyre_load_ratio_peak",
)


def loop_metrics(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
    x0: Float[Array, " 6"] | None = None,
    *,
    full: bool = False,
    unroll: int = 1,
) -> dict[str, Array]:
    """The closed loop of `simulate`, reduced online to metrics (module docstring).

    **Arguments:** as `simulate` and `compute_metrics`; `sim` must be the default fixed-step
    RK4 (`solver = "rk4"`, `n_sub = 1`, not adaptive). `full` (static): also the
    comfort, travel and road-holding metrics (`FULL_KEYS`; default only `J_KEYS`); `unroll`
    (static): samples per scan iteration.

    **Returns:** a dict of scalars with the keys and meanings of `compute_metrics` (`J_KEYS` or
    `FULL_KEYS`, plus the controller's counters). Vmappable: a batch is
    `eqx.filter_vmap(loop_metrics)`.
    """
    require_x64("loop_metrics")
    if sim.solver != "rk4" or sim.n_sub != 1 or sim.adaptive:
        raise ValueError("loop_metrics runs the default RK4, one step per sample; use simulate")
    dtype = jnp.result_type(float)
    x = jnp.zeros(6, dtype) if x0 is None else jnp.asarray(x0, dtype)
    n = sim.n_steps
    zero = jnp.zeros((), dtype)
    acc = {"J": zero, "count": jnp.zeros((), jnp.int32)}
    if full:
        acc.update(u_peak=zero, u2=zero, acc2=zero, acc_peak=zero, y_peak=zero, defl2=zero, load_peak=zero)
    carry0 = (
        x,
        controller.init(plant, sim.Ts),
        jnp.asarray(Status.OK, jnp.int32),
        jnp.asarray(n, jnp.int32),
        acc,
    )
    static = (plant.ms + plant.mu) * 9.81

    def body(carry, kr):
        k, r = kr
        x, cstate, status, k_fail, acc = carry
        t = k * sim.Ts
        y = x[1] - x[0]
        w = road(t)
        u, cstate_new = controller.step(cstate, t, Measurement(y=y, x=x, w=w), r)
        alive = status == Status.OK
        u_ok = jnp.isfinite(u)
        u_applied = jnp.where(alive & u_ok, u, 0.0)
        x_new = _advance(sim, x, t, (plant, road, u_applied))[0]
        finite = jnp.all(jnp.isfinite(x_new))
        code = jnp.select(
            [~u_ok, ~finite, jnp.abs(x_new[1] - x_new[0]) > sim.travel_limit],
            [Status.CONTROLLER_FAILURE, Status.NONFINITE, Status.TRAVEL_LIMIT],
            Status.OK,
        )
        fail_now = alive & (code != Status.OK)
        valid = alive & ~fail_now  # this sample counts: k < k_fail
        status_new = jnp.where(alive, code, status).astype(status.dtype)
        k_fail = jnp.where(fail_now, k.astype(k_fail.dtype), k_fail)
        keep = alive & finite & u_ok
        x_next = jnp.where(keep, x_new, x)
        cstate_next = controller.freeze(alive, cstate_new, cstate)
        err = ((y - r) / settings.y_max) ** 2 + (u_applied / settings.u_max) ** 2
        new = {"J": acc["J"] + jnp.where(valid, err, 0.0), "count": acc["count"] + valid}
        if full:
            susp, act = _forces(x, plant)
            body_acc = (susp + act) / plant.ms
            defl = x[1] - w

            def mx(name, v):
                new[name] = jnp.where(valid, jnp.maximum(acc[name], v), acc[name])

            def sm(name, v):
                new[name] = acc[name] + jnp.where(valid, v, 0.0)

            mx("u_peak", jnp.abs(u_applied))
            sm("u2", u_applied**2)
            sm("acc2", body_acc**2)
            mx("acc_peak", jnp.abs(body_acc))
            mx("y_peak", jnp.abs(y))
            sm("defl2", defl**2)
            mx("load_peak", jnp.abs(plant.kt * defl) / static)
        return (x_next, cstate_next, status_new, k_fail, new), None

    ks = jnp.arange(n)
    rs = jax.vmap(reference)(ks * sim.Ts)
    (x, cfinal, status, k_fail, acc), _ = jax.lax.scan(body, carry0, (ks, rs), unroll=unroll)
    return _finish(acc, status, k_fail, controller.counters(cfinal), settings, full)


def _finish(acc, status, k_fail, counters, settings, full):
    cnt = acc["count"]
    some = cnt > 0

    def mean(s):
        return jnp.where(some, s / jnp.maximum(cnt, 1), jnp.nan)

    def peak(v):
        return jnp.where(some, v, jnp.nan)

    m = {"J": mean(acc["J"]), "J_partial": status != Status.OK, "status": status, "k_fail": k_fail}
    if full:
        m.update(
            control_peak_pct=100 * peak(acc["u_peak"]) / settings.u_max,
            control_rms=jnp.sqrt(mean(acc["u2"])),
            body_acc_rms=jnp.sqrt(mean(acc["acc2"])),
            body_acc_peak=peak(acc["acc_peak"]),
            travel_max=peak(acc["y_peak"]),
            tyre_deflection_rms=jnp.sqrt(mean(acc["defl2"])),
            tyre_load_ratio_peak=peak(acc["load_peak"]),
        )
    for key in ("n_g_floor", "n_saturated"):
        m[key] = jnp.asarray(counters.get(key, jnp.zeros_like(status)))
    return m


def batch_metrics(
    plant: PlantParams,
    road: AbstractRoad,
    controller: AbstractController,
    reference: StepSequence,
    sim: Simulator,
    settings: MetricSettings,
    *,
    axes: tuple,
    batch: int,
    full: bool = False,
    unroll: int = 1,
) -> dict[str, Array]:
    """`loop_metrics` for a batch of scenarios, with the state laid out component-major.

    `eqx.filter_vmap(loop_metrics)` gives the loop a `(B, 6)` state, whose RK4 combination XLA
    writes through a strided layout (profiled: the largest kernel of the loop). Here the batch
    is explicit: the state is a `(6, B)` array (each component contiguous over the batch), the
    vector field is evaluated on it directly (the plant's arithmetic is elementwise, so a
    `PlantParams` whose leaves are scalars or `(B,)` arrays broadcasts), and only the
    controller step and the road are `vmap`-ed inside the loop body.

    **Arguments:** as `loop_metrics`, plus `axes = (plant_axes, road_axes, controller_axes)`:
    `jax.vmap` `in_axes` prefixes saying which leaves of `plant`, `road` and `controller` carry
    the batch on axis 0 (`None`: shared by every scenario), and `batch`, the batch size B. Every
    batched leaf of `plant` must have shape `(B,)`.

    **Returns:** the dict of `loop_metrics`, each value of shape `(B,)`.
    """
    require_x64("batch_metrics")
    if sim.solver != "rk4" or sim.n_sub != 1 or sim.adaptive:
        raise ValueError("batch_metrics runs the default RK4, one step per sample; use simulate")
    plant_axes, road_axes, ctrl_axes = axes
    dtype = jnp.result_type(float)
    B = batch
    n = sim.n_steps

    road_batched = any(a is not None for a in jax.tree.leaves(road_axes, is_leaf=lambda a: a is None))

    def road_at(t):  # shared by the batch (a scalar) unless some road leaf is batched
        if not road_batched:
            return road(t)
        return jax.vmap(lambda rd: rd(t), in_axes=(road_axes,))(road)

    def vf(t, x, u):
        dx = _drift_terms(x, plant)
        valve = spool_command(u, plant) / plant.tau
        dx[3] = dx[3] + plant.kt * road_at(t) / plant.mu
        dx[5] = dx[5] + valve
        return jnp.stack([jnp.broadcast_to(a, (B,)) for a in dx])

    def rk4(t, x, u):
        tb = t + sim.Ts
        dt = tb - t
        k1 = dt * vf(t, x, u)
        k2 = dt * vf(t + 0.5 * dt, x + 0.5 * k1, u)
        k3 = dt * vf(t + 0.5 * dt, x + 0.5 * k2, u)
        k4 = dt * vf(tb, x + k3, u)
        return jnp.stack(
            [x[i] + (k1[i] * (1 / 6) + k2[i] * (1 / 3) + k3[i] * (1 / 3) + k4[i] * (1 / 6)) for i in range(6)]
        )

    def ctrl_step(ctrl, cstate, alive, t, y, x, w, r):
        u, new = ctrl.step(cstate, t, Measurement(y=y, x=x, w=w), r)
        return u, ctrl.freeze(alive, new, cstate)

    vstep = jax.vmap(ctrl_step, in_axes=(ctrl_axes, 0, 0, None, 0, 1, 0, None))
    cstate0 = jax.vmap(lambda c, p: c.init(p, sim.Ts), in_axes=(ctrl_axes, plant_axes), axis_size=B)(
        controller, plant
    )
    zero = jnp.zeros(B, dtype)
    acc = {"J": zero, "count": jnp.zeros(B, jnp.int32)}
    if full:
        acc.update(u_peak=zero, u2=zero, acc2=zero, acc_peak=zero, y_peak=zero, defl2=zero, load_peak=zero)
    carry0 = (
        jnp.zeros((6, B), dtype),
        cstate0,
        jnp.full(B, Status.OK, jnp.int32),
        jnp.full(B, n, jnp.int32),
        acc,
    )
    static = (plant.ms + plant.mu) * 9.81

    # Software-pipelined: step k's failure check (finite and within the travel limit at
    # x_{k+1}) and its contribution to the sums are resolved at the start of iteration k + 1,
    # on the carried state, and the last one after the scan. Checked inside the step, every
    # consumer of the RK4 result (the check, the sums, the carry) was a fusion that recomputed
    # the RK4 combination, the largest kernels of the loop in the profile. The state is not
    # frozen after a failure (`simulate` keeps the last finite state): nothing reads it then
    # (status, k_fail, the sums and the controller state are frozen, the input applied is 0).
    def resolve(x, status, k_fail, acc, pend):
        alive = pend["alive"]
        finite = jnp.all(jnp.isfinite(x), axis=0)
        code = jnp.where(
            ~pend["u_ok"],
            Status.CONTROLLER_FAILURE,
            jnp.where(
                ~finite,
                Status.NONFINITE,
                jnp.where(jnp.abs(x[1] - x[0]) > sim.travel_limit, Status.TRAVEL_LIMIT, Status.OK),
            ),
        )
        fail_now = alive & (code != Status.OK)
        valid = alive & ~fail_now
        status = jnp.where(alive, code, status).astype(status.dtype)
        k_fail = jnp.where(fail_now, pend["k"].astype(k_fail.dtype), k_fail)
        new = {"J": acc["J"] + jnp.where(valid, pend["J"], 0.0), "count": acc["count"] + valid}
        for name in MAX_KEYS if full else ():
            new[name] = jnp.where(valid, jnp.maximum(acc[name], pend[name]), acc[name])
        for name in SUM_KEYS if full else ():
            new[name] = acc[name] + jnp.where(valid, pend[name], 0.0)
        return status, k_fail, new

    def body(carry, kr):
        k, r = kr
        x, cstate, status, k_fail, acc, pend = carry
        status, k_fail, acc = resolve(x, status, k_fail, acc, pend)
        t = k * sim.Ts
        y = x[1] - x[0]
        w = road_at(t)
        alive = status == Status.OK
        u, cstate_next = vstep(controller, cstate, alive, t, y, x, jnp.broadcast_to(w, (B,)), r)
        u_ok = jnp.isfinite(u)
        u_applied = jnp.where(alive & u_ok, u, 0.0)
        # Through a `cond` (`k >= 0`, always true): XLA cannot fuse across it, so the input is
        # computed once. Otherwise XLA fuses the controller's arithmetic (for the FBL, its
        # closed-form Lie derivatives) into each of the four RK4 stages' kernels and computes it
        # four times per sample (`optimization_barrier` does not stop that). J is bit-identical.
        u_applied = jax.lax.cond(k >= 0, lambda a: a, lambda a: a * 0.0, u_applied)
        x_next = rk4(t, x, u_applied)
        err = ((y - r) / settings.y_max) ** 2 + (u_applied / settings.u_max) ** 2
        pend = {"alive": alive, "u_ok": u_ok, "k": jnp.broadcast_to(k, (B,)), "J": err}
        if full:
            susp, act = _forces(x, plant)
            body_acc = (susp + act) / plant.ms
            defl = x[1] - w
            pend.update(
                u_peak=jnp.abs(u_applied),
                acc_peak=jnp.abs(body_acc),
                y_peak=jnp.abs(y),
                load_peak=jnp.abs(plant.kt * defl) / static,
                u2=u_applied**2,
                acc2=body_acc**2,
                defl2=defl**2,
            )
        pend = {key: jnp.broadcast_to(v, (B,)) for key, v in pend.items()}
        return (x_next, cstate_next, status, k_fail, acc, pend), None

    ks = jnp.arange(n)
    rs = jax.vmap(reference)(ks * sim.Ts)
    pend0 = {"alive": jnp.zeros(B, bool), "u_ok": jnp.ones(B, bool), "k": jnp.zeros(B, ks.dtype)}
    pend0.update({key: zero for key in ("J",) + ((MAX_KEYS + SUM_KEYS) if full else ())})
    (x, cfinal, status, k_fail, acc, pend), _ = jax.lax.scan(body, carry0 + (pend0,), (ks, rs), unroll=unroll)
    status, k_fail, acc = resolve(x, status, k_fail, acc, pend)
    counters = jax.vmap(lambda c, s: c.counters(s), in_axes=(ctrl_axes, 0))(controller, cfinal)
    return _finish(acc, status, k_fail, counters, settings, full)


def batch_axes(tree, where=None):
    """A `jax.vmap` `in_axes` prefix for `tree`: `0` at the leaves `where(tree)` selects (a
    node or a sequence of nodes, as in `eqx.tree_at`), `None` elsewhere; `where=None`: no leaf
    batched. E.g. `batch_axes(plant, lambda p: p.ms)`."""
    axes = jax.tree.map(lambda _: None, tree)
    if where is None:
        return axes
    return eqx.tree_at(where, axes, replace_fn=lambda _: 0, is_leaf=lambda x: x is None)
