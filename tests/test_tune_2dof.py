"""The tuning objective of configs/tune_fbl_2dof.toml (the two-degree-of-freedom FBL, a loop that
contracts) has an informative gradient: forward-mode autodiff agrees with central finite
differences taken at the tuner's own step size, and the first-order prediction of a step's loss
change has the sign and size of the real change. The same check on the travel-only FBL fails
(its loop is chaotic: the derivative is noise)."""

from __future__ import annotations

import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax.cli.common import read_config
from avss_jax.cli.tune import prepare
from avss_jax.studies.tune_objective import objective, value_and_grad

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _problem(config, sets=(), members=2):
    """The tuner's problem for `config` (`avss tune`'s own set-up), with `members` jittered bumps."""
    sets = [*sets, f"tune.members={members}"]
    prep = prepare(*read_config(os.path.join(ROOT, "configs", config), sets, scenario=True))
    return prep["problem"], prep["settings"], prep["t"]["learning_rate"]


def _check(prob, settings, h):
    """Autodiff gradient and central differences at step `h` along each parameter, at the start."""
    vg = eqx.filter_jit(lambda th, p: value_and_grad(th, p, settings))
    f = eqx.filter_jit(lambda th, p: objective(th, p, settings)[0])
    th = jnp.asarray(prob.theta0())
    (loss, _), g = vg(th, prob)
    n = th.shape[0]
    fd = np.array([(float(f(th + h * e, prob)) - float(f(th - h * e, prob))) / (2 * h) for e in np.eye(n)])
    return float(loss), np.asarray(g), fd


@pytest.mark.slow
def test_two_dof_objective_gradient_matches_finite_differences_at_the_step_size():
    prob, settings, lr = _problem("tune_fbl_2dof.toml")
    loss, g, fd = _check(prob, settings, lr)
    assert np.isfinite(loss) and np.all(np.isfinite(g))
    # the largest components agree to 30 % at the tuner's step size (a finite step of 0.05 in
    # log-frequency sees the curvature too), and every component within 10 % of the largest
    big = np.abs(fd) > 0.1 * np.max(np.abs(fd))
    assert np.all(np.sign(g[big]) == np.sign(fd[big])), (g, fd)
    assert np.all(np.abs(g[big] - fd[big]) <= 0.3 * np.abs(fd[big])), (g, fd)
    # a normalised step against the gradient lowers the loss, by about what it predicts
    f = eqx.filter_jit(lambda th, p: objective(th, p, settings)[0])
    th = jnp.asarray(prob.theta0())
    step = -lr * g / np.linalg.norm(g)
    drop = loss - float(f(th + step, prob))
    predicted = -float(g @ step)
    assert 0.3 * predicted < drop < 3 * predicted, (drop, predicted)
