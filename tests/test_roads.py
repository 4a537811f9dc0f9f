"""ISO 8608 road power: every octave gets the standard's power, the variance is the
standard's integral over the band, for every class; `road.t_fade` takes effect."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax.config import build_road, resolve
from avss_jax.model.roads import ISO8608, ISO8608_CLASSES, N0

N_MIN, N_MAX = 0.011, 2.83


def _integral(gd0, a, b):
    """int_a^b Gd0 (n/n0)^-2 dn."""
    return gd0 * N0**2 * (1 / a - 1 / b)


def _line_variance(road):
    amp = np.sqrt(2 * float(road.Gd0) * np.asarray(road.band))
    return np.asarray(road.n), amp**2 / 2  # a cosine of amplitude A has variance A^2/2


@pytest.mark.parametrize("road_class", list(ISO8608_CLASSES))
def test_iso8608_octaves_and_variance(road_class):
    road = ISO8608.make(road_class, 30.0, key=jax.random.key(3))
    gd0 = ISO8608_CLASSES[road_class]
    n, var = _line_variance(road)
    assert np.all(np.diff(np.log(n)) > 0) and np.allclose(np.diff(np.log(n)), np.log(n[1] / n[0]))
    total = _integral(gd0, N_MIN, N_MAX)
    assert var.sum() == pytest.approx(total, rel=0.05)
    assert var.sum() == pytest.approx(total, rel=1e-12)  # exact by construction
    # ISO 8608 octave bands: centres n0 2^k, edges / and * sqrt(2); those inside the band
    checked = 0
    for k in range(-4, 6):
        lo, hi = N0 * 2.0**k / np.sqrt(2), N0 * 2.0**k * np.sqrt(2)
        if lo < N_MIN or hi > N_MAX:
            continue
        got = var[(n >= lo) & (n < hi)].sum()
        assert got == pytest.approx(_integral(gd0, lo, hi), rel=0.10), (road_class, k)
        checked += 1
    assert checked == 7
    # and the octaves from n_min up, which the old evenly spaced lines got worst (lowest: 2.6x)
    for j in range(8):
        lo, hi = N_MIN * 2.0**j, N_MIN * 2.0 ** (j + 1)
        got = var[(n >= lo) & (n < hi)].sum()
        assert got == pytest.approx(_integral(gd0, lo, hi), rel=0.10), (road_class, j)


def test_iso8608_time_series_has_the_standard_variance():
    """The profile itself, sampled over 2000 s after the fade: its variance is the integral."""
    road = ISO8608.make("C", 30.0, key=jax.random.key(0))
    t = np.arange(0.5, 2000.0, 0.01)
    n, var = _line_variance(road)
    w = np.zeros_like(t)
    amp = np.sqrt(2 * var)
    for a, f, ph in zip(amp, n * 30.0, np.asarray(road.phase)):
        w += a * np.cos(2 * np.pi * f * t + ph)
    assert float(road(1000.0)) == pytest.approx(w[np.searchsorted(t, 1000.0)], abs=1e-9)
    total = _integral(ISO8608_CLASSES["C"], N_MIN, N_MAX)
    assert np.var(w) == pytest.approx(total, rel=0.05)
    assert np.sqrt(total) == pytest.approx(0.0152, abs=5e-5)  # class C RMS, 15.2 mm


def test_road_t_fade_takes_effect():
    def road(**kw):
        cfg = resolve({"road": {"kind": "iso8608", "seed": 1, **kw}})
        return build_road(cfg["road"])

    default, slow, none = road(), road(t_fade=2.0), road(t_fade=0.0)
    assert float(default.t_fade) == 0.5 and float(slow.t_fade) == 2.0
    for t in (0.25, 1.0, 1.5):
        full = float(none(t))
        assert abs(full) > 1e-4
        assert float(slow(t)) == pytest.approx(full * t / 2.0, rel=1e-12)
        assert float(default(t)) == pytest.approx(full * min(t / 0.5, 1.0), rel=1e-12)
    assert float(slow(3.0)) == pytest.approx(float(none(3.0)), rel=1e-12)
    assert float(jnp.abs(slow(0.0))) == 0.0
