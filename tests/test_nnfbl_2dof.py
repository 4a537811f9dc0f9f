"""NN control in a loop that settles: `nnfbl_2dof` of configs/paper.toml (the two-degree-of-freedom
FBL with the Lie network `G~` for `Lg Lf^3 h`, its weights and gains trained through the closed
loop by `avss tune configs/tune_nnfbl_2dof.toml`) meets the requirements, settles and contracts;
the tuner's gradient with respect to the network weights agrees with finite differences."""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_fbl_2dof import _perturbed, _run, _scenario

from avss_jax.cli.common import read_config
from avss_jax.cli.tune import prepare
from avss_jax.config import ConfigError
from avss_jax.controllers.nnfbl_2dof import NNTwoDOF
from avss_jax.sim.experiment import evaluate
from avss_jax.studies.tune_objective import objective

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TUNE = os.path.join(ROOT, "configs", "tune_nnfbl_2dof.toml")


@pytest.fixture(scope="module")
def paper():
    return _scenario("paper.toml")


def test_nn_two_dof_meets_settles_and_contracts(paper):
    assert isinstance(paper.controllers["nnfbl_2dof"], NNTwoDOF)
    y0, m, settle = _run(paper, "nnfbl_2dof", 0.0)
    _, pid, _ = _run(paper, "pid", 0.0)
    assert int(m["status"]) == 0
    assert bool(m["meets_requirements"]), (float(m["rise_time_s"]), float(m["overshoot_pct"]))
    assert float(m["J"]) < float(pid["J"])
    assert float(settle) <= 1e-3  # within 1 mm of r from 2.5 s to the 3.5 s step
    y14, _, _ = _run(paper, "nnfbl_2dof", 1e-14)
    assert float(jnp.max(jnp.abs(y14 - y0))) <= 1e-9


def test_identified_network_with_the_trained_gains_does_not_meet(paper):
    """The trained gains with the identified (open-loop) network instead of the trained one
    overshoot: the weights' closed-loop training is part of what makes the law meet."""
    c = paper.controllers["nnfbl_2dof"]
    ident = read_config(TUNE, scenario=True)[1].controllers["nnfbl_2dof"]
    w, w_ident = (np.asarray(k.nets.g.layers[0].weight) for k in (c, ident))
    assert w.shape == w_ident.shape and not np.array_equal(w, w_ident)
    mixed = eqx.tree_at(lambda k: k.nets, c, ident.nets)
    _, m, _ = _perturbed(paper.plant, paper.road, mixed, paper.reference, paper.sim, paper.metrics, 0.0)
    assert int(m["status"]) == 0
    assert not bool(m["meets_requirements"]) and float(m["overshoot_pct"]) > 5.0


def _problem(sets=()):
    sets = ["sim.t_final=0.8", "tune.members=1", "tune.validate_members=0", *sets]
    return prepare(*read_config(TUNE, sets, scenario=True))


def test_weight_gradient_matches_finite_differences():
    """Reverse-mode gradient of the tuner's objective with respect to `G~`'s weights, on a
    0.8 s horizon (the first step's rise and overshoot), against central differences along
    random directions in weight space."""
    prep = _problem()
    prob, settings = prep["problem"], prep["settings"]
    n0 = prob.n_scalars
    assert prob.n_params - n0 == prob.w0.shape[0] > 50  # the weights are in theta
    f = eqx.filter_jit(lambda th: objective(th, prob, settings)[0])
    vg = eqx.filter_jit(jax.value_and_grad(lambda t: objective(t, prob, settings)[0]))
    th = jnp.asarray(prob.theta0())
    loss, g = vg(th)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(g)))
    gw = np.asarray(g)[n0:]
    assert np.linalg.norm(gw) > 0
    rng = np.random.default_rng(0)
    h = 1e-3
    for _ in range(3):
        d = np.zeros(th.shape[0])
        d[n0:] = rng.standard_normal(gw.shape[0])
        d /= np.linalg.norm(d)
        fd = (float(f(th + h * d)) - float(f(th - h * d))) / (2 * h)
        ad = float(np.asarray(g) @ d)
        assert abs(ad - fd) <= 1e-3 * max(abs(fd), 1e-3 * np.linalg.norm(gw)), (ad, fd)


def test_train_needs_reverse_mode_and_a_network_term():
    with pytest.raises(ConfigError, match="tune.gradient"):
        _problem(["tune.gradient=forward"])
    with pytest.raises(ConfigError, match="tune.train"):
        _problem(['tune.train=["f"]'])


def test_initial_state_difference_is_amplified_at_rest_then_damped(paper):
    """From exact rest the exact plant's `sqrt|v|` damper (infinite slope at zero strut velocity)
    amplifies a 1e-13 m initial difference to tens of micrometres in both two-degree-of-freedom
    laws (the Table 4 ensemble's spread of `nnfbl_2dof`'s overshoot); both damp it, the NN law
    more slowly (docs/controllers.md#nnfbl_2dof)."""
    sc = paper
    dev = {}
    for name in ("fbl_2dof", "nnfbl_2dof"):
        ys = [
            np.asarray(
                _evaluate(sc.plant, sc.road, sc.controllers[name], sc.reference, sc.sim, sc.metrics, x0).y
            )
            for x0 in (jnp.zeros(6), jnp.zeros(6).at[1].set(1e-13))
        ]
        d = np.abs(ys[1] - ys[0])
        dev[name] = (d[:250].max(), d[3250:3500].max())
    for early, late in dev.values():
        assert early > 1e-6 and late < early
    assert dev["nnfbl_2dof"][1] > dev["fbl_2dof"][1]


@eqx.filter_jit
def _evaluate(plant, road, ctrl, reference, sim, metrics, x0):
    return evaluate(plant, road, ctrl, reference, sim, metrics, x0)[0]
