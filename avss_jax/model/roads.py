"""Road profiles `w(t)` (m) as PyTrees, evaluated at any `t` so that solver sub-steps see the
exact road. All numeric fields are arrays, so sweeps over them are traced.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .params import ParameterError, _f, check_nonnegative, check_positive

__all__ = [
    "AbstractRoad",
    "Flat",
    "Bump",
    "Step",
    "Sine",
    "ISO8608",
    "ISO8608Road",
    "ISO8608_CLASSES",
    "GD0_MAX",
    "iso8608_class_of",
]


class AbstractRoad(eqx.Module):
    """A road profile: `road(t) -> w(t)` in metres."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike) -> Float[Array, ""]: ...


class Flat(AbstractRoad):
    """No disturbance, `w = 0`."""

    def __call__(self, t):
        return jnp.zeros_like(jnp.asarray(t, dtype=float))


class Bump(AbstractRoad):
    """The eq (5) bump, generalised to one period.

    `w(t) = a/2 (1 - cos(2 pi V (t - t_start) / lam))` for `t_start <= t <= t_start + lam/V`,
    zero otherwise. The paper prints the window 1.25-1.5 s with the cosine of `2 pi V t / lam`:
    that window is exactly one period `lam / V` only at V = 30 m/s, lam = 7.5 m, where the two
    forms are identical (`2 pi V 1.25 / lam = 10 pi`). At other speeds the printed form would cut
    the cosine mid-period and put a step in the road; the generalised form keeps one clean bump.
    """

    a: Float[Array, ""] = eqx.field(converter=_f, default=0.11)
    V: Float[Array, ""] = eqx.field(converter=_f, default=30.0)
    lam: Float[Array, ""] = eqx.field(converter=_f, default=7.5)
    t_start: Float[Array, ""] = eqx.field(converter=_f, default=1.25)

    def __check_init__(self):
        check_positive(self, ("V", "lam"))
        check_nonnegative(self, ("t_start",))

    def __call__(self, t):
        s = t - self.t_start
        inside = (s >= 0) & (s <= self.lam / self.V)
        return jnp.where(inside, 0.5 * self.a * (1 - jnp.cos(2 * jnp.pi * self.V * s / self.lam)), 0.0)


class Step(AbstractRoad):
    """A kerb: `w = height` for `t >= t_start`."""

    height: Float[Array, ""] = eqx.field(converter=_f, default=0.02)
    t_start: Float[Array, ""] = eqx.field(converter=_f, default=1.0)

    def __call__(self, t):
        return jnp.where(t >= self.t_start, self.height, 0.0)


class Sine(AbstractRoad):
    """A sinusoidal road `w = amplitude sin(2 pi freq (t - t_start))` for `t >= t_start`."""

    amplitude: Float[Array, ""] = eqx.field(converter=_f, default=0.01)
    freq: Float[Array, ""] = eqx.field(converter=_f, default=1.5)
    t_start: Float[Array, ""] = eqx.field(converter=_f, default=0.0)

    def __check_init__(self):
        check_positive(self, ("freq",))

    def __call__(self, t):
        s = t - self.t_start
        return jnp.where(s >= 0, self.amplitude * jnp.sin(2 * jnp.pi * self.freq * s), 0.0)


# ISO 8608 displacement PSD at n0 = 0.1 cycle/m, geometric mean of each class (m^3).
ISO8608_CLASSES = {c: 16e-6 * 4.0**i for i, c in enumerate("ABCDEFGH")}
# The largest roughness accepted (m^3): above class H's upper limit (2 x its mean, 0.52 m^3), so
# that a value typed in 1e-6 m^3 (`Gd0 = 256` for class C) is refused rather than run.
GD0_MAX = 1.0


def iso8608_class_of(Gd0: float) -> str | None:
    """The ISO 8608 class whose range holds `Gd0` (m^3), or None outside A-H. Each class spans a
    factor 4 around its geometric mean, from half to twice it (A: below 32e-6 m^3)."""
    for c, g in ISO8608_CLASSES.items():
        if (c == "A" and 0 < Gd0 < 2 * g) or g / 2 <= Gd0 < 2 * g:
            return c
    return None


N0 = 0.1  # ISO 8608 reference spatial frequency (cycle/m)


MAX_ISO_TERMS = 10_000  # road.n_terms: every solver stage sums them


class ISO8608Road(eqx.Module):
    """The `[road]` keys of kind `iso8608`: what `ISO8608.make` takes, with its defaults; the
    phases come from `seed`. `build()` makes the road."""

    road_class: str = "C"
    # the roughness Gd(n0) in m^3, traced (a sweep axis); given, it replaces the
    # class's geometric mean (the class then names only the default)
    Gd0: float | None = None
    V: float = 30.0
    seed: int = 0
    n_terms: int = 200
    t_fade: float = 0.5

    def __check_init__(self):
        if self.road_class not in ISO8608_CLASSES:
            raise ParameterError("road_class", f"must be one of A-H, got {self.road_class!r}")
        if not 2 <= self.n_terms <= MAX_ISO_TERMS:
            raise ParameterError("n_terms", f"must be in 2..{MAX_ISO_TERMS}, got {self.n_terms}")
        if self.seed < 0:
            raise ParameterError("seed", f"must be >= 0, got {self.seed}")
        if self.t_fade < 0:
            raise ParameterError("t_fade", f"must be >= 0, got {self.t_fade}")
        if self.Gd0 is not None and not 0 < self.Gd0 <= GD0_MAX:
            raise ParameterError(
                "Gd0",
                f"must be in (0, {GD0_MAX:g}] m^3 (ISO 8608 class means: A 1.6e-05, B 6.4e-05, "
                f"C 0.000256, D 0.001024, ... H 0.262), got {self.Gd0!r}",
            )
        check_positive(self, ("V",))

    def build(self) -> ISO8608:
        return ISO8608.make(
            self.road_class,
            self.V,
            key=jax.random.key(self.seed),
            n_terms=self.n_terms,
            t_fade=self.t_fade,
            Gd0=self.Gd0,
        )


class ISO8608(AbstractRoad):
    """A random road of ISO 8608 class A-H at speed V, as a closed-form sum of sinusoids.

    `w(t) = sum_i sqrt(2 Gd0 b_i) cos(2 pi n_i V t + phi_i)` for the displacement PSD
    `Gd(n) = Gd0 (n / n0)^-2`, `n0 = 0.1` cycle/m. The band `[n_min, n_max]` is cut into
    `n_terms` bands of equal logarithmic width; line `i` sits at its band's geometric centre
    `n_i` and carries exactly the standard's power in its band, `Gd0 b_i` with
    `b_i = int (n/n0)^-2 dn = n0^2 (1/n_lo - 1/n_hi)`. So every octave gets its standard power
    and the variance is the standard's integral over `[n_min, n_max]` (class C, 0.011-2.83
    cycle/m: RMS 15.2 mm). (Evenly spaced lines weighted by `Gd(n_i) dn` would give the lowest
    line, where the PSD is steepest, far more than its octave's power, and the road too much
    variance.) Phases `phi_i` are uniform from the seed. Use `ISO8608.make`. The profile is faded
    in linearly over `t_fade` seconds so that the car, which starts at rest at w = 0, does not see
    a step at t = 0.

    `Gd0` is a traced leaf, so a sweep over roughness (`road.Gd0`, e.g. the class means
    16e-6, 64e-6, 256e-6, 1024e-6 m^3 for A-D) does not recompile; `make(Gd0=...)` sets it
    directly, in place of the class's geometric mean.
    """

    Gd0: Float[Array, ""]
    V: Float[Array, ""]
    n: Float[Array, " k"]
    band: Float[Array, " k"]  # b_i (cycle/m): line i's variance is Gd0 * band_i
    phase: Float[Array, " k"]
    t_fade: Float[Array, ""] = eqx.field(converter=_f, default=ISO8608Road.t_fade)

    def __check_init__(self):
        check_nonnegative(self, ("t_fade",))

    @classmethod
    def make(
        cls,
        road_class: str = ISO8608Road.road_class,
        V: float = ISO8608Road.V,
        *,
        key: PRNGKeyArray,
        n_terms: int = ISO8608Road.n_terms,
        n_min: float = 0.011,
        n_max: float = 2.83,
        t_fade: float = ISO8608Road.t_fade,
        Gd0: float | None = None,
    ) -> ISO8608:
        """The road of class `road_class` (or roughness `Gd0`, m^3) at speed `V` (m/s), phases
        from `key`, `n_terms` lines over `[n_min, n_max]` cycle/m, faded in over `t_fade` s."""
        if road_class not in ISO8608_CLASSES:
            raise ValueError(f"road class must be one of A-H, got {road_class!r}")
        if Gd0 is not None and not 0 < Gd0 <= GD0_MAX:
            raise ValueError(f"Gd0 must be in (0, {GD0_MAX:g}] m^3, got {Gd0!r}")
        if not 0 < n_min < n_max or n_terms < 1:
            raise ValueError(f"need 0 < n_min < n_max and n_terms >= 1, got {n_min}, {n_max}, {n_terms}")
        edges = np.geomspace(n_min, n_max, n_terms + 1)
        n = np.sqrt(edges[:-1] * edges[1:])
        band = N0**2 * (1 / edges[:-1] - 1 / edges[1:])
        phase = jax.random.uniform(key, (n_terms,), maxval=2 * np.pi)
        return cls(
            jnp.asarray(ISO8608_CLASSES[road_class] if Gd0 is None else Gd0, dtype=float),
            jnp.asarray(V, dtype=float),
            jnp.asarray(n),
            jnp.asarray(band),
            phase,
            t_fade,
        )

    def __call__(self, t):
        amp = jnp.sqrt(2 * self.Gd0 * self.band)
        fade = jnp.clip(t / jnp.maximum(self.t_fade, 1e-12), 0.0, 1.0)
        return fade * jnp.sum(amp * jnp.cos(2 * jnp.pi * self.n * self.V * t + self.phase))
