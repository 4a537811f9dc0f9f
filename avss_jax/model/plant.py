"""The 6-state servo-hydraulic quarter car, eqs (1)-(16), as a pure JAX vector field.

State `x = [x1, x2, x3, x4, x5, x6]`: body and wheel displacement (m), body and wheel velocity
(m/s), actuator pressure drop (Pa), spool displacement (m). Output `y = h(x) = x2 - x1`, eq (7).

Choices made on purpose (`docs/model.md` states each one and its reason):

1. **Sign** (`docs/model.md#actuator-sign`). The paper prints `-A x5` on the body and `+A x5` on
   the wheel; together with eq (3) that is positive feedback (an eigenvalue at +363 rad/s). We use
   the consistent sign of the source model (Fialho & Balas 2002): `+A x5` on the body, `-A x5` on
   the wheel, eq (3) as printed.
2. **Phi** (`docs/model.md#phi-product`) is the orifice-law product
   `sgn(Ps - sgn(x6) x5) * sqrt(|Ps - sgn(x6) x5|)`, not the printed sum `phi1 + phi2`.
3. **Valve** (`docs/model.md#valve-range`). eq (4) becomes
   `dx6/dt = (clip(Kv u, ±x6_max) - x6) / tau` (`PlantParams`).
4. **Smoothing** (`docs/model.md#smoothing`). With `eps_v, eps_x6, eps_p > 0` the non-smooth
   terms are replaced by
   - `|v|`            -> `sqrt(v^2 + eps_v^2) - eps_v`,
   - `sgn(v) sqrt|v|` -> `v / (v^2 + eps_v^2)^(1/4)`,
   - `sgn(x6)`        -> `tanh(x6 / eps_x6)`,
   - `sgn(z) sqrt|z|` in Phi -> `z / (z^2 + eps_p^2)^(1/4)`,
   which are C-infinity and tend to the exact terms as eps -> 0. With eps = 0 the exact terms are
   used, and their derivatives at the kinks are made finite with the "double where" trick so
   that gradients never become NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .params import PlantParams

__all__ = [
    "smooth_abs",
    "signed_sqrt",
    "smooth_sign",
    "smooth_terms_derivatives",
    "smooth_sign_derivative",
    "spool_command",
    "vector_field",
    "drift",
    "input_vector",
    "travel",
    "tyre_force",
    "outputs",
    "linearise",
]


def smooth_abs(v: Array, eps: Array) -> Array:
    """`|v|` for eps = 0, else `sqrt(v^2 + eps^2) - eps`."""
    s = v * v + eps * eps
    safe = jnp.where(s > 0, s, 1.0)
    return jnp.where(s > 0, jnp.sqrt(safe), 0.0) - eps


def signed_sqrt(v: Array, eps: Array) -> Array:
    """`sgn(v) sqrt(|v|)` for eps = 0, else `v / (v^2 + eps^2)^(1/4)`."""
    s = v * v + eps * eps
    safe = jnp.where(s > 0, s, 1.0)
    return jnp.where(s > 0, _over_quartic_root(v, safe), 0.0)


def _reciprocal(w: Array) -> Array:
    """`1 / w` for `w > 0`, computed so that XLA keeps the division.

    XLA rewrites `a / sqrt(b)` to `a * rsqrt(b)`, and its CPU code for an f64 `rsqrt` is a
    scalar call per element (`1 / sqrt`, the same bits) that LLVM cannot vectorise, so every
    loop around it would run scalar (without it, the batch loop's kernels use AVX2 where the
    instruction set allows it, as at the native default; under the SSE4.2 cap,
    `AVSS_XLA_ISA=SSE4_2`, LLVM still keeps their f64 `sqrt` scalar,
    `benchmarks/profile_isa.py`). The inner `abs` (an identity for `w > 0`) hides the `sqrt` from
    that rewrite, the outer one the `1 / w` from `(1 / a) / b -> 1 / (a b)`: the result has the
    bits of the `rsqrt` form."""
    return jnp.abs(1.0 / jnp.abs(w))


def _differentiated_as(plain):
    """Decorator: the function as written when only evaluated, `plain` (value and derivatives)
    when differentiated (`jax.custom_jvp`). XLA compiles `plain` differently by context (under a
    `jvp` the `sqrt` has more users and is not rewritten to `rsqrt`), so this keeps the bits of
    `plain` in every context: forward kernels, gradients and Lie derivatives
    (`tests/test_plant.py`, which swaps `.plain` back in to compare)."""

    def wrap(fast):
        f = jax.custom_jvp(fast)
        f.defjvp(lambda primals, tangents: jax.jvp(plain, primals, tangents))
        f.plain = plain
        return f

    return wrap


@_differentiated_as(lambda v, safe: v / jnp.sqrt(jnp.sqrt(safe)))
def _over_quartic_root(v: Array, safe: Array) -> Array:
    """`v / safe^(1/4)` for `safe > 0`, vectorisable (`_reciprocal`). sqrt(sqrt(.)) rather than
    `**0.25`: XLA lowers a real power to exp/log (several times the cost); the two agree to an
    ulp."""
    return v * _reciprocal(jnp.sqrt(jnp.sqrt(safe)))


@_differentiated_as(lambda r: 1.0 / jnp.sqrt(r))
def _inverse_sqrt(r: Array) -> Array:
    """`r^(-1/2)` for `r > 0`, vectorisable (`_reciprocal`)."""
    return _reciprocal(jnp.sqrt(r))


def smooth_sign(v: Array, eps: Array) -> Array:
    """`sgn(v)` for eps = 0, else `tanh(v / eps)`. A `lax.cond` on `eps > 0` rather than a
    `where` of both: the exact plant (eps = 0) then skips the `tanh`, once per vector-field call
    (a visible share of an exact-plant trajectory's time; the same bits). Under `vmap` over `eps`
    it becomes a `select` of both branches, which computes the `tanh` as a `where` would; so it is
    for an `eps` with one value per scenario of a component-major batch."""
    safe = jnp.where(eps > 0, eps, 1.0)
    if jnp.ndim(eps) > 0:
        return jnp.where(eps > 0, jnp.tanh(v / safe), jnp.sign(v))
    return jax.lax.cond(eps > 0, lambda: jnp.tanh(v / safe), lambda: jnp.sign(v))


def smooth_terms_derivatives(v: Array, eps: Array):
    """The first two derivatives in `v` of `smooth_abs(v, eps)` and `signed_sqrt(v, eps)`, in
    closed form: with `s = v^2 + eps^2`, `(v / s^(1/2), eps^2 / s^(3/2))` and `(s^(-5/4) (v^2/2 +
    eps^2), v s^(-9/4) (-v^2/4 - 3 eps^2/2))`; 0 where `s = 0`, as the `jvp` of their double
    `where`. For eps = 0 they are the derivatives of `|v|` and `sgn(v) sqrt|v|` away from 0.

    **Returns:** `(abs_1, abs_2, sqrt_1, sqrt_2)`.
    """
    s = v * v + eps * eps
    pos = s > 0
    safe = jnp.where(pos, s, 1.0)
    r = jnp.sqrt(safe)
    q = _inverse_sqrt(r)  # s^(-1/4)
    e2 = eps * eps
    abs_1 = jnp.where(pos, v / r, 0.0)
    abs_2 = jnp.where(pos, e2 / (safe * r), 0.0)
    sqrt_1 = jnp.where(pos, q / safe * (0.5 * v * v + e2), 0.0)
    sqrt_2 = jnp.where(pos, v * q / (safe * safe) * (-0.25 * v * v - 1.5 * e2), 0.0)
    return abs_1, abs_2, sqrt_1, sqrt_2


def smooth_sign_derivative(v: Array, eps: Array) -> Array:
    """`d smooth_sign(v, eps) / dv`: `(1 - tanh^2(v / eps)) / eps`, 0 for eps = 0 (as its `jvp`)."""
    safe = jnp.where(eps > 0, eps, 1.0)
    th = jnp.tanh(v / safe)
    return jnp.where(eps > 0, (1.0 - th * th) / safe, 0.0)


def spool_command(u: ArrayLike, p: PlantParams) -> Array:
    """The valve's commanded spool position `clip(Kv u, ±x6_max)` (eq (4) with a valve gain)."""
    return jnp.clip(p.Kv * u, -p.x6_max, p.x6_max)


def _forces(x: Array, p: PlantParams):
    """Suspension spring + damper force on the body (N), and the actuator force `A x5`."""
    x1, x2, x3, x4, x5, _ = x
    d = x2 - x1
    v = x4 - x3
    spring = p.ks_lin * d + p.ks_nl * d**3
    damper = p.bs_lin * v - p.bs_sym * smooth_abs(v, p.eps_v) + p.bs_nl * signed_sqrt(v, p.eps_v)
    return spring + damper, p.A * x5


def _drift_terms(x, p: PlantParams):
    _, x2, x3, x4, x5, x6 = x
    susp, act = _forces(x, p)
    z = p.Ps - smooth_sign(x6, p.eps_x6) * x5
    phi = signed_sqrt(z, p.eps_p)
    return [
        x3,
        x4,
        (susp + act) / p.ms,
        (-susp - act - p.kt * x2) / p.mu,
        # `bypass` (`PlantParams`): an open bypass lets no pressure difference build.
        (1.0 - p.bypass) * (p.gamma * phi * x6 - p.beta * x5 - p.alpha * p.A * (x3 - x4)),
        -x6 / p.tau,
    ]


def drift(x: Float[Array, " 6"], p: PlantParams) -> Float[Array, " 6"]:
    """`f(x)` of eqs (8), (11)-(16), consistent sign, no road, no input."""
    return jnp.stack(_drift_terms(x, p))


def input_vector(p: PlantParams) -> Float[Array, " 6"]:
    """`g(x)` of eq (9) times the valve gain: `[0, 0, 0, 0, 0, Kv / tau]` (unsaturated)."""
    z = jnp.zeros((), dtype=p.tau.dtype)
    return jnp.stack([z, z, z, z, z, p.Kv / p.tau])


GRAVITY = 9.81  # m/s^2: the static tyre load is (ms + mu) g


def tyre_force(defl: Array, p: PlantParams) -> Array:
    """The dynamic tyre force `kt (w - x2)` (N, positive: compressed beyond the static load) for
    the tyre deflection `defl = x2 - w`. With `p.tyre = "unilateral"` it is no lower than minus the
    static load `(ms + mu) g`: past that the tyre leaves the road and pulls on nothing, where the
    paper's linear spring (`"linear"`, the default) would pull the wheel back down. The kink at
    lift-off is in the force, not in the state, so the loop stays differentiable (one-sided
    derivative at the instant of lift-off)."""
    f = -p.kt * defl
    if p.tyre == "unilateral":
        f = f + _lift(f, p)
    return f


def _lift(f: Array, p: PlantParams) -> Array:
    """What the unilateral tyre adds to the linear force `f`: `max(0, -(ms + mu) g - f)`, exactly 0
    while the wheel is on the road (so that there the two tyres give the same bits)."""
    return jnp.maximum(-(p.ms + p.mu) * GRAVITY - f, 0.0)


def vector_field(t: ArrayLike, x: Float[Array, " 6"], args: tuple) -> Float[Array, " 6"]:
    """`dx/dt = f(x) + g(x) u + p(w)`, eq (6), in the diffrax `f(t, y, args)` form.

    **Arguments:**

    - `t`: time (s); the road is evaluated at `t` itself, so sub-steps see the exact road.
    - `x`: the state.
    - `args`: `(params, road, u)`, with `u` held constant over the call (zero-order hold).

    **Returns:** the state derivative. The input enters saturated by `spool_command`.
    """
    p, road, u = args
    dx = _drift_terms(x, p)
    w = road(t)
    valve = spool_command(u, p) / p.tau
    wheel = p.kt * w / p.mu  # eq (10)
    if p.tyre == "unilateral":  # `tyre_force`: the tyre does not pull the wheel down
        wheel = wheel + _lift(-p.kt * (x[1] - w), p) / p.mu
    # One `stack` of the six components rather than `drift(...).at[i].add(...)`: each scatter is
    # a separate kernel on the XLA CPU runtime, and this runs 4 times per RK4 step.
    dx[3] = dx[3] + wheel
    dx[5] = dx[5] + valve
    return jnp.stack(dx)


def travel(x: Float[Array, "... 6"]) -> Float[Array, ...]:
    """Suspension travel `y = x2 - x1`, eq (7)."""
    return x[..., 1] - x[..., 0]


def outputs(x: Float[Array, "n 6"], w: Float[Array, " n"], p: PlantParams) -> dict[str, Float[Array, " n"]]:
    """The signals users measure, for a trajectory `x` under road `w`.

    **Returns:** a dict with
    - `travel` (m), `y = x2 - x1`;
    - `body_acc` (m/s^2), sprung-mass acceleration `dx3/dt` (ride comfort);
    - `tyre_deflection` (m), `x2 - w`;
    - `tyre_load` (N), the dynamic tyre force `kt (w - x2)` (`tyre_force`; positive = compressed
      beyond static);
    - `tyre_load_ratio`, `|tyre_load| / ((ms + mu) g)` against the static load (road holding);
    - `actuator_force` (N), `A x5` on the body.
    """
    susp, act = _forces(x.T, p)
    defl = x[:, 1] - w
    static = (p.ms + p.mu) * GRAVITY
    load = tyre_force(defl, p)
    return {
        "travel": travel(x),
        "body_acc": (susp + act) / p.ms,
        "tyre_deflection": defl,
        "tyre_load": load,
        "tyre_load_ratio": jnp.abs(load) / static,
        "actuator_force": act,
    }


def linearise(p: PlantParams, x0: Float[Array, " 6"] | None = None) -> Float[Array, "6 6"]:
    """Jacobian `df/dx` at `x0` (default the origin), by autodiff of `drift`.

    Use the smooth plant (`p.smoothed()` with a small `eps_v`) or `bs_nl = bs_sym = 0` to get the
    linear spring and damper: at zero relative velocity the exact `sqrt|v|` term has an infinite
    slope.
    """

    x0 = jnp.zeros(6) if x0 is None else x0
    return jax.jacfwd(drift)(x0, p)
