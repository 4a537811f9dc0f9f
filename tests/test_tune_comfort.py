"""`avss tune` on the skyhook FBL (kind `fbl_sky`) with comfort and tyre-load weights.

The config checks are instant; the objective, its gradient and the CLI run compile the forward-mode
closed loop of a 0.6 s horizon (minutes on a loaded 2-core machine), so they are marked slow.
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
from avss_jax.model.comfort import weighted_rms
from avss_jax.model.plant import outputs
from avss_jax.model.poles import PoleParam
from avss_jax.sim.simulate import simulate
from avss_jax.studies.tune_objective import Problem, objective, value_and_grad
from avss_jax.studies.tune_scenarios import make_scenarios
from avss_jax.studies.tune_settings import TuneSettings

SHORT = (
    SHORT_BUMP
    + """
[[controllers]]
name = "passive"
kind = "passive"
[[controllers]]
name = "sky"
kind = "fbl_sky"
poles = [-60.0, -60.0, -69.0, -69.0]
sky = 0.0285
[[controllers]]
name = "fbl"
kind = "fbl"
"""
)


def _write(tmp_path, text):
    path = os.path.join(tmp_path, "c.toml")
    with open(path, "w") as f:
        f.write(text)
    return path


@pytest.mark.parametrize(
    "tune, key",
    [
        ("controller = 'sky'\nw_comfort = -1.0", "tune.w_comfort"),
        ("controller = 'sky'\nw_tyre = 'high'", "tune.w_tyre"),
        ("controller = 'fbl'\nsky = true", "tune.sky"),  # fbl has no sky gain
        ("controller = 'sky'\nsky = 1", "tune.sky"),
        ("controller = 'passive'", "tune.controller"),
    ],
)
def test_bad_comfort_tune_keys_exit_2(tmp_path, capsys, tune, key):
    path = _write(tmp_path, SHORT + "\n[tune]\n" + tune + "\n")
    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", path, "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"avss: error: {key}"), err
    assert not os.path.exists(out)
    # a zero starting sky gain cannot be log-parameterised
    text = SHORT.replace("sky = 0.0285", "sky = 0.0") + "\n[tune]\ncontroller = 'sky'\nsky = true\n"
    assert cli.main(["tune", _write(tmp_path, text), "--out", out]) == 2
    assert "tune.sky: the starting sky gain must be > 0" in capsys.readouterr().err


def _problem(tune_sky=True):
    import tomllib

    cfg = resolve(tomllib.loads(SHORT))
    sc = build(cfg)
    plants, roads, _ = make_scenarios(sc.plant, sc.road)
    param = PoleParam(("real", "real", "real", "real"), Ts=sc.sim.Ts)
    prob = Problem(
        param, sc.controllers["sky"], plants, roads, sc.reference, sc.sim, sc.metrics, tune_sky=tune_sky
    )
    return prob, sc


@pytest.mark.slow
def test_comfort_terms_are_the_weighted_metrics_and_gradients_match_fd():
    prob, sc = _problem()
    theta = jnp.asarray(prob.theta0([-60.0, -60.0, -69.0, -69.0]))
    assert prob.n_params == 5 and float(jnp.exp(theta[-1])) == pytest.approx(0.0285, rel=1e-12)
    on = TuneSettings(w_comfort=0.3, w_tyre=2.0)
    f_on = eqx.filter_jit(lambda th, p: objective(th, p, on))
    l_on, parts = f_on(theta, prob)
    # weight 0 (the default): the terms are not in the program (traced only, not compiled)
    _, parts_off = jax.eval_shape(lambda th: objective(th, prob, TuneSettings()), theta)
    assert "p_comfort" not in parts_off and "p_tyre" not in parts_off
    c, t = float(parts["p_comfort"][0]), float(parts["p_tyre"][0])
    rest = sum(
        getattr(on, f"w_{k}") * float(parts[f"p_{k}"][0])
        for k in ("model", "speed", "rise", "guard", "saturation", "travel")
    ) + on.w_overshoot * float(parts["p_overshoot"][0])
    np.testing.assert_allclose(float(l_on), float(parts["J"][0]) + rest + 0.3 * c + 2.0 * t, rtol=1e-9)
    # the terms are the comfort metrics of the objective's own run (smoothed plant, soft guards)
    import dataclasses

    ctrl = dataclasses.replace(prob.controller_at(theta), soft=True)
    ctrl = eqx.tree_at(lambda k: k.model.eps_v, ctrl, jnp.maximum(ctrl.model.eps_v, on.eps_v))
    sp = sc.plant.smoothed(eps_v=on.eps_v)
    sim = dataclasses.replace(sc.sim, travel_limit=1e3)
    sol = eqx.filter_jit(simulate)(sp, sc.road, ctrl, sc.reference, sim)
    out = outputs(sol.x, sol.w, sp)
    np.testing.assert_allclose(c, float(weighted_rms(out["body_acc"], sim.Ts)), rtol=1e-9)
    np.testing.assert_allclose(t, float(jnp.sqrt(jnp.mean(out["tyre_load_ratio"] ** 2))), rtol=1e-9)
    # forward-mode gradient (poles and the sky gain) against central differences
    vg = eqx.filter_jit(lambda th, p: value_and_grad(th, p, on))
    (loss, _), g = vg(theta, prob)
    np.testing.assert_allclose(float(loss), float(l_on), rtol=1e-12)
    h = 1e-5
    f = lambda th: float(f_on(th, prob)[0])  # noqa: E731
    fd = np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(prob.n_params)])
    g = np.asarray(g)
    err = np.abs(g - fd) / np.maximum(np.abs(fd), 1e-3 * np.max(np.abs(fd)))
    assert np.all(err < FD_GRAD_RTOL), (g, fd)
    assert g[-1] != 0  # the sky gain is in the objective


@pytest.mark.slow
def test_tune_fbl_sky_smoke_writes_sky_and_comfort(tmp_path, capsys):
    text = SHORT + (
        "\n[tune]\ncontroller = 'sky'\niterations = 1\nfactors = ['real', 'real', 'real', 'real']\n"
        "sky = true\nprefilter = false\nw_comfort = 0.2\nw_tyre = 2.0\nvalidate_members = 1\n"
        "[tune.scenarios]\nV = [30.0]\n"
    )
    out = os.path.join(tmp_path, "out")
    assert cli.main(["tune", _write(tmp_path, text), "--out", out]) == 0
    with open(os.path.join(out, "history.csv")) as f:
        lines = f.read().strip().splitlines()
    header = lines[0].split(",")
    assert len(lines) == 1 + 2 and header[-1] == "sky" and "prefilter_pole" not in header
    assert {"p_comfort", "p_tyre"} <= set(header)
    with open(os.path.join(out, "metrics.json")) as f:
        m = json.load(f)
    assert m["before"]["sky"] == pytest.approx(0.0285, rel=1e-12) and m["after"]["sky"] > 0
    assert "w_comfort" in m["selection"]["rule"]
    v = m["before"]["validation"]
    assert v["score"] == pytest.approx(
        v["J_mean"] + 0.2 * v["body_acc_wk_rms_mean"] + 2.0 * v["tyre_load_rms_ratio_mean"]
    )
    assert "sky 0.0285 s" in capsys.readouterr().out
    # tuned.toml carries the selected sky gain and runs, with the tuned entry's ratio to passive
    import tomllib

    with open(os.path.join(out, "tuned.toml"), "rb") as f:
        tuned = tomllib.load(f)
    sky = next(c for c in tuned["controllers"] if c["name"] == "sky")
    assert sky["sky"] == pytest.approx(m["after"]["sky"], rel=1e-15)
    run_out = os.path.join(tmp_path, "run")
    assert cli.main(["run", os.path.join(out, "tuned.toml"), "--out", run_out]) == 0
    with open(os.path.join(run_out, "metrics.json")) as f:
        assert "body_acc_wk_rms" in json.load(f)["sky"]["ratio_to_passive"]
