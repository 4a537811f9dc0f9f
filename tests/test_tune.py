"""Pole parameterisation, the differentiable tuning objective and `avss tune`.

Short horizons throughout (0.8 s with a step at 0.1 s) so that the file runs in about a minute.
"""

from __future__ import annotations

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FD_GRAD_RTOL, SHORT_BUMP

from avss_jax import cli
from avss_jax.config import build, resolve
from avss_jax.controllers.fbl import PAPER_POLES
from avss_jax.model.poles import PoleParam, char_poly
from avss_jax.sim.simulate import simulate
from avss_jax.studies.tune_objective import Problem, objective, value_and_grad, with_poles
from avss_jax.studies.tune_rollout import rollout
from avss_jax.studies.tune_scenarios import make_scenarios
from avss_jax.studies.tune_settings import TuneSettings

STRUCTURES = [("pair", "pair"), ("real", "real", "real", "real"), ("real", "pair", "real")]


@pytest.mark.parametrize("factors", STRUCTURES)
@pytest.mark.parametrize("s_max", [None, 150.0])
def test_poles_stay_stable_for_any_theta(factors, s_max):
    rng = np.random.default_rng(0)
    for domain in ("continuous", "discrete"):
        param = PoleParam(factors, domain=domain, s_max=s_max, Ts=1e-3)
        # |z| = exp(-exp(a) Ts) rounds to 1 in float64 for a < -36: the discrete scale stays finite
        for scale in (0.1, 3.0, 30.0) if domain == "continuous" else (0.1, 1.0, 3.0):
            theta = jnp.asarray(scale * rng.standard_normal((64, param.n_params)))
            re, im = jax.vmap(param.poles)(theta)
            re, im = np.asarray(re), np.asarray(im)
            assert np.all(np.isfinite(re)) and np.all(np.isfinite(im))
            if domain == "continuous":
                assert np.all(re < 0)
                if s_max is not None:
                    assert np.all(np.hypot(re, im) < s_max * (1 + 1e-12))
            else:
                mag = np.hypot(re, im)
                assert np.all(mag < 1)
                if s_max is not None:
                    assert np.all(mag > np.exp(-s_max * 1e-3) * (1 - 1e-12))
            # the one pole-to-polynomial map (poles.char_poly) against numpy.poly: real
            # coefficients (conjugate pairs) for every theta
            for k in range(0, 64, 7):
                z = re[k] + 1j * im[k]
                np.testing.assert_allclose(
                    np.asarray(char_poly(jnp.asarray(z))), np.real(np.poly(z))[1:], rtol=1e-10, atol=1e-14
                )
                np.testing.assert_allclose(np.imag(np.poly(z)), 0.0, atol=1e-12 * np.abs(np.poly(z)).max())


def test_from_poles_round_trip_and_fbl_coefficients():
    param = PoleParam(("pair", "pair"))
    theta = param.from_poles([list(p) for p in PAPER_POLES])
    re, im = param.poles(theta)
    np.testing.assert_allclose(re, [p[0] for p in PAPER_POLES], rtol=1e-12)
    np.testing.assert_allclose(im, [p[1] for p in PAPER_POLES], rtol=1e-9)
    assert param.as_list(theta)[0] == pytest.approx([-0.7, 2.43e-7], rel=1e-9)
    reals = PoleParam(("real", "real", "pair"), s_max=200.0)
    th = reals.from_poles([-60.0, -69.0, [-50.0, 20.0], [-50.0, -20.0]])
    np.testing.assert_allclose(reals.poles(th)[0], [-60, -69, -50, -50], rtol=1e-12)
    with pytest.raises(ValueError):
        reals.from_poles([-60.0, -250.0, [-50.0, 20.0], [-50.0, -20.0]])  # breaks s_max
    with pytest.raises(ValueError):
        param.from_poles([-1.0, -2.0, -3.0, -3.0])  # not a conjugate pair
    # the FBL's polynomial is that of the tuned poles (numpy.poly as the oracle)
    sc = build(resolve({"controllers": [{"name": "fbl", "kind": "fbl"}]}))
    th = jnp.asarray([1.3, 0.4, 4.0, -0.2])
    ctrl = with_poles(sc.controllers["fbl"], param, th)
    re, im = (np.asarray(v) for v in param.poles(th))
    np.testing.assert_allclose(ctrl.coeffs, np.real(np.poly(re + 1j * im))[1:], rtol=1e-12)


def _short_problem(factors=("pair", "pair")):
    raw = {
        "road": {"kind": "bump", "t_start": 0.4},
        "reference": {"times": [0.1], "levels": [0.02]},
        "sim": {"t_final": 0.8},
        "controllers": [{"name": "fbl", "kind": "fbl"}],
    }
    sc = build(resolve(raw))
    param = PoleParam(factors)
    plants, roads, _ = make_scenarios(sc.plant, sc.road, V=[30.0, 20.0], a=[0.08])
    return Problem(param, sc.controllers["fbl"], plants, roads, sc.reference, sc.sim, sc.metrics), sc


def test_rollout_matches_simulate():
    prob, sc = _short_problem()
    param = prob.param
    ctrl = with_poles(sc.controllers["fbl"], param, param.from_poles([-60, -60, -69, -69]))
    a = eqx.filter_jit(simulate)(sc.plant, sc.road, ctrl, sc.reference, sc.sim)
    b = eqx.filter_jit(rollout)(sc.plant, sc.road, ctrl, sc.reference, sc.sim, 25, True)
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_array_equal(np.asarray(a.u), np.asarray(b.u))
    assert int(a.status) == int(b.status)


def test_objective_gradient_matches_finite_differences():
    prob, _ = _short_problem()
    param = prob.param
    for agg in ("softmax",):
        settings = TuneSettings(aggregate=agg)
        vg = eqx.filter_jit(lambda th, p: value_and_grad(th, p, settings))
        f = eqx.filter_jit(lambda th, p: objective(th, p, settings)[0])
        points = [
            param.from_poles([-60, -60, -69, -69]),
            param.from_poles([[-40, 15], [-40, -15], -80, -80]),
            param.from_poles([-25, -25, -30, -30]),
        ]
        for th in points:
            (loss, _), g = vg(th, prob)
            assert np.isfinite(float(loss))
            h = 1e-5
            fd = np.array(
                [(f(th + h * e, prob) - f(th - h * e, prob)) / (2 * h) for e in np.eye(param.n_params)]
            )
            g = np.asarray(g)
            err = np.abs(g - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
            assert np.all(err < FD_GRAD_RTOL), (th, g, fd)


def _write(tmp_path, text):
    path = os.path.join(tmp_path, "c.toml")
    with open(path, "w") as f:
        f.write(text)
    return path


SHORT = (
    SHORT_BUMP
    + """
[[controllers]]
name = "fbl"
kind = "fbl"
poles = [-60.0, -60.0, -69.0, -69.0]
"""
)


@pytest.mark.parametrize(
    "tune, key",
    [
        ("bogus = 1", "tune.bogus"),
        ("iterations = 'ten'", "tune.iterations"),
        ("learning_rate = true", "tune.learning_rate"),
        ("factors = ['pair', 'triple']", "tune.factors"),
        ("aggregate = 'median'", "tune.aggregate"),
        ("w_rise = -1.0", "tune.w_rise"),
        ("controller = 'pid'", "tune.controller"),
        ("[tune.scenarios]\nV = [30.0]\nspeed = [1.0]", "tune.scenarios.speed"),
        ("[tune.holdout]\na = 'big'", "tune.holdout.a"),
    ],
)
def test_bad_tune_keys_exit_2(tmp_path, capsys, tune, key):
    path = _write(tmp_path, SHORT + "\n[tune]\n" + tune + "\n")
    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", path, "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"avss: error: {key}") and "\n" not in err, err
    assert not os.path.exists(out)


def test_tune_smoke_writes_all_outputs(tmp_path, capsys):
    text = SHORT + (
        "\n[tune]\niterations = 2\nfactors = ['real', 'real', 'real', 'real']\n"
        "[tune.scenarios]\nV = [30.0]\n[tune.holdout]\nV = [20.0]\na = [0.08]\n"
    )
    path = _write(tmp_path, text)
    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", path, "--out", out]) == 0
    for f in ("tuned.toml", "history.csv", "metrics.json", "figures/loss.png"):
        assert os.path.isfile(os.path.join(out, f)), f
    assert os.path.isfile(os.path.join(out, "figures", "travel_before_after.png"))
    with open(os.path.join(out, "metrics.json")) as f:
        m = json.load(f)
    for when in ("before", "after"):
        for s in ("tuning", "holdout"):
            row = m[when][s]["scenarios"][0]
            assert {"J", "rise_time_s", "overshoot_pct", "status", "n_g_floor"} <= set(row)
    with open(os.path.join(out, "history.csv")) as f:
        assert len(f.read().strip().splitlines()) == 1 + 3
    assert "it    2" in capsys.readouterr().err
    # tuned.toml is a complete config for `avss run`
    run_out = os.path.join(tmp_path, "run")
    assert cli.main(["run", os.path.join(out, "tuned.toml"), "--out", run_out]) == 0
