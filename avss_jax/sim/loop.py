"""The closed loop of eqs (6)-(16): one sample body, and one way to run it.

`run` is the only closed loop in the package. `simulate` runs it for one trajectory with the
trajectory stored; `evaluate` stores it and measures it; `evaluate_batch` (sweeps, ensembles,
the tuner's validation) runs a batch with the metrics accumulated in the carry
(`avss_jax.sim.online`) and nothing stored per sample; the tuner's rollout runs it in
`jax.checkpoint`-ed segments.

**One sample** `k` at `t_k = k Ts`: the controller reads `Measurement(y, x, w, ahead)` (`ahead`:
the road at `t_k` plus its `preview()` offsets, for a controller with road preview) and the
reference `r(t_k)`, its input is applied through a zero-order hold, and `simulator.advance`
integrates the plant to `t_{k+1}`. Failures are values, never exceptions, so a batch is never aborted: the
first of a non-finite input, a solver failure, a non-finite state or `|y| > travel_limit` sets
the `Status` and `k_fail = k`, after which the state and the controller are frozen and `u = 0`.

**Software-pipelined.** Step `k`'s check (the state at `t_{k+1}` finite and inside the travel
limit) and the metrics of sample `k` are resolved at the start of iteration `k + 1`, on the
carried state, and the last after the scan. Checked inside the step, every consumer of the RK4
result is a kernel that recomputes the RK4 combination on the XLA CPU runtime.

**The batch layout.** With `batch=B` the state is component-major, `(6, B)`, each component
contiguous over the batch: the plant's arithmetic is elementwise, so the vector field runs on it
directly, with every `PlantParams`, `Simulator` and `MetricSettings` leaf a scalar or a `(B,)`
array; only the controller (and a batched road or reference) is `vmap`-ed inside the body.
`vmap` of a one-trajectory loop gives a `(B, 6)` state instead, whose RK4 update XLA writes through
a strided layout. The batch layout needs the default inlined RK4; other solvers run the
one-trajectory body under `vmap`.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..controllers import Measurement
from . import online
from .simulator import Simulator, Status, advance


class LoopOutput(NamedTuple):
    """What `run` returns: `metrics` (the dict of `compute_metrics`, or None without settings),
    `outs` (the stored
    `(x, y, u)` per sample, or None), and the final `x`, controller state, `status`, `k_fail`."""

    metrics: dict | None
    outs: tuple | None
    x_final: jax.Array
    cstate: object
    status: jax.Array
    k_fail: jax.Array


def no_axes(tree):
    """A `vmap` `in_axes` prefix of `tree` with no leaf batched."""
    return jax.tree.map(lambda _: None, tree)


def _batched(axes) -> bool:
    return any(a is not None for a in jax.tree.leaves(axes, is_leaf=lambda a: a is None))


def run(
    plant,
    road,
    controller,
    reference,
    sim: Simulator,
    settings=None,
    x0=None,
    *,
    batch: int | None = None,
    axes: tuple | None = None,
    record: bool = False,
    segment: int = 0,
) -> LoopOutput:
    """Run the sampled closed loop (module docstring).

    **Arguments:**

    - `plant`, `road`, `controller`, `reference`, `sim`: as `simulate`.
    - `settings`: the `MetricSettings`, to measure the run online; None: no metrics.
    - `x0`: the initial state, `(6,)`, or `(B, 6)` with `batch`; default at rest.
    - `batch` (static): None for one run, or the batch size `B`.
    - `axes`: with `batch`, the `vmap` `in_axes` prefixes of `(plant, road, controller,
      reference)` saying which leaves carry the batch on axis 0 (`None`: shared).
    - `record` (static): store `(x, y, u)` per sample.
    - `segment` (static): if > 0, run the samples in `jax.checkpoint`-ed segments of this many
      (it must divide `sim.n_steps`): memory O(n / segment + segment) on a backward pass.

    **Returns:** a `LoopOutput`.
    """
    n = sim.n_steps
    if batch is not None and (sim.solver != "rk4" or sim.adaptive):
        return _vmapped(plant, road, controller, reference, sim, settings, x0, batch, axes, record)
    bshape = () if batch is None else (batch,)
    if batch is None:
        p_ax = rd_ax = c_ax = ref_ax = None
    else:
        p_ax, rd_ax, c_ax, ref_ax = (
            (no_axes(plant), no_axes(road), no_axes(controller), no_axes(reference)) if axes is None else axes
        )
    dtype = jnp.result_type(float)

    def over(ax, fn, *args):  # `fn` per scenario where `ax` batches a leaf, else once
        if batch is None or not _batched(ax):
            return fn(*args)
        in_axes = (ax,) + (None,) * (len(args) - 1)
        return eqx.filter_vmap(fn, in_axes=in_axes, axis_size=batch)(*args)

    def road_at(t):
        return over(rd_ax, lambda rd, t: rd(t), road, t)

    plant_run = controller.acting_on(plant)  # the passive baseline's bypass
    road_arg = road if batch is None else road_at  # what `vector_field` calls as `road(t)`
    if batch is None:
        cstate0 = controller.init(plant, sim.Ts)
    else:
        cstate0 = eqx.filter_vmap(lambda c, p: c.init(p, sim.Ts), in_axes=(c_ax, p_ax), axis_size=batch)(
            controller, plant
        )

    offsets = tuple(float(s) for s in controller.preview())

    def road_ahead(t):  # `(p,) + bshape`, or None without preview
        if not offsets:
            return None
        return jnp.stack([jnp.broadcast_to(road_at(t + s), bshape) for s in offsets])

    def ctrl_step(ctrl, cstate, alive, t, y, x, w, ahead, r):
        u, new = ctrl.step(cstate, t, Measurement(y=y, x=x, w=w, ahead=ahead), r)
        return u, ctrl.freeze(alive, new, cstate)

    if batch is None:
        cstep = ctrl_step
    else:
        cstep = eqx.filter_vmap(
            ctrl_step,
            in_axes=(c_ax, 0, 0, None, 0, 1, 0, 1 if offsets else None, 0 if _batched(ref_ax) else None),
            axis_size=batch,
        )

    ks = jnp.arange(n)
    ref_batched = batch is not None and _batched(ref_ax)
    rs = None if ref_batched else jax.vmap(reference)(ks * sim.Ts)
    if settings is not None:
        ctx, acc0 = online.init(reference, settings, plant, sim, bshape, jnp.shape(road_at(0.0)))
    else:
        ctx, acc0 = None, {}

    def resolve(x, x_prev, status, k_fail, acc, pend):
        """Step `k - 1`'s check on `x = x_k`, and sample `k - 1`'s metrics."""
        alive = pend["alive"]
        finite = jnp.all(jnp.isfinite(x), axis=0)
        code = jnp.where(
            ~pend["u_ok"],
            Status.CONTROLLER_FAILURE,
            jnp.where(
                ~pend["solver_ok"],
                Status.SOLVER_FAILURE,
                jnp.where(
                    ~finite,
                    Status.NONFINITE,
                    jnp.where(jnp.abs(x[1] - x[0]) > sim.travel_limit, Status.TRAVEL_LIMIT, Status.OK),
                ),
            ),
        )
        fail_now = alive & (code != Status.OK)
        status_new = jnp.where(alive, code, status).astype(status.dtype)
        k_fail = jnp.where(fail_now, pend["k"].astype(k_fail.dtype), k_fail)
        keep = alive & finite & pend["u_ok"] & pend["solver_ok"]
        x = jnp.where(keep, x, x_prev)  # freeze at the last finite state
        if settings is not None:
            # pend0 (k = -1) is not valid and not a road change: adding it changes nothing.
            k = pend["k"]
            y = x_prev[1] - x_prev[0]
            acc = online.update(
                ctx,
                acc,
                settings,
                plant,
                k,
                k * sim.Ts,
                alive & ~fail_now,
                x_prev,
                y,
                pend["r"],
                pend["u"],
                pend["w"],
                pend["a"],
            )
        return x, status_new, k_fail, acc

    def body(carry, kr):
        k, r = kr
        x, x_prev, cstate, status, k_fail, acc, pend = carry
        x, status, k_fail, acc = resolve(x, x_prev, status, k_fail, acc, pend)
        t = k * sim.Ts
        if r is None:
            r = over(ref_ax, lambda ref, t: ref(t), reference, t)
        y = x[1] - x[0]
        w = road_at(t)
        alive = status == Status.OK
        u, cstate_next = cstep(
            controller, cstate, alive, t, y, x, jnp.broadcast_to(w, bshape), road_ahead(t), r
        )
        u_ok = jnp.isfinite(u)
        u_applied = jnp.where(alive & u_ok, u, 0.0)
        if batch is not None:
            # Through a `cond` (`k >= 0`, always true): XLA cannot fuse across it, so the input
            # is computed once. Otherwise XLA fuses the controller's arithmetic (for the FBL, its
            # closed-form Lie derivatives) into each of the four RK4 stages' kernels.
            u_applied = jax.lax.cond(k >= 0, lambda a: a, lambda a: a * 0.0, u_applied)
        x_next, solver_ok, dx = advance(sim, x, t, (plant_run, road_arg, u_applied))
        pend = {
            "alive": alive,
            "u_ok": u_ok,
            "solver_ok": jnp.broadcast_to(solver_ok, bshape),
            "a": dx[2],  # the body acceleration at x (`acting_on` changes only the valve)
            "k": k,  # r and w: shared (scalars) unless the reference or road is batched
            "u": u_applied,
            "r": r,
            "w": w,
        }
        out = (x, y, u_applied) if record else None
        return (x_next, x, cstate_next, status, k_fail, acc, pend), out

    if x0 is None:
        x0 = jnp.zeros((6,) + bshape, dtype)
    else:
        x0 = jnp.asarray(x0, dtype)
        x0 = x0.T if x0.ndim == 2 else jnp.broadcast_to(x0.reshape((6,) + (1,) * len(bshape)), (6,) + bshape)
    zero = jnp.zeros(bshape, dtype)
    pend0 = {
        "alive": zero < 0,
        "u_ok": zero == 0,
        "solver_ok": zero == 0,
        "a": zero,
        "k": jnp.array(-1, ks.dtype),
        "u": zero,
        "r": jnp.zeros(jnp.shape(rs[0]) if rs is not None else bshape, dtype),
        "w": jnp.zeros(jnp.shape(road_at(0.0)), dtype),
    }
    carry0 = (
        x0,
        x0,
        cstate0,
        jnp.full(bshape, Status.OK, jnp.int32),
        jnp.full(bshape, n, jnp.int32),
        acc0,
        pend0,
    )
    xs = (ks, rs)
    if segment > 0:
        if n % segment:
            raise ValueError(f"segment = {segment} must divide the {n} samples")

        @jax.checkpoint
        def seg(carry, kr):
            return jax.lax.scan(body, carry, kr)

        xs = jax.tree.map(lambda a: a.reshape(n // segment, segment), xs)
        carry, outs = jax.lax.scan(seg, carry0, xs)
        outs = None if outs is None else jax.tree.map(lambda a: a.reshape(n, *a.shape[2:]), outs)
    else:
        carry, outs = jax.lax.scan(body, carry0, xs)
    x, x_prev, cstate, status, k_fail, acc, pend = carry
    x, status, k_fail, acc = resolve(x, x_prev, status, k_fail, acc, pend)
    if batch is None:
        counters = controller.counters(cstate)
    else:
        counters = eqx.filter_vmap(lambda c, s: c.counters(s), in_axes=(c_ax, 0), axis_size=batch)(
            controller, cstate
        )
    metrics = None if settings is None else online.finish(ctx, acc, settings, status, k_fail, counters)
    return LoopOutput(metrics, outs, x, cstate, status, k_fail)


def _vmapped(plant, road, controller, reference, sim, settings, x0, batch, axes, record):
    """`run` of a batch as `vmap` of the one-trajectory loop (the solvers other than the inlined
    RK4), with the outputs' batch axis where the component-major batch has it."""
    x0 = jnp.zeros((batch, 6)) if x0 is None else jnp.broadcast_to(jnp.asarray(x0, float), (batch, 6))
    axes = (no_axes(plant), no_axes(road), no_axes(controller), no_axes(reference)) if axes is None else axes

    def one(p, rd, c, ref, x):
        return run(p, rd, c, ref, sim, settings, x, record=record)

    out = eqx.filter_vmap(one, in_axes=tuple(axes) + (0,), axis_size=batch)(
        plant, road, controller, reference, x0
    )
    return out._replace(x_final=out.x_final.T)
