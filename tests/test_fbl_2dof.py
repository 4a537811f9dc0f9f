"""The two-degree-of-freedom FBL (`fbl_2dof` of configs/paper.toml): it meets the paper's
requirements on the paper scenario, it settles after the bump, and its loop contracts (a tiny
change of the plant moves the travel by a tiny amount), unlike the travel-only FBL."""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from avss_jax import config as C
from avss_jax.cli.common import read_config
from avss_jax.controllers.fbl_sky import SkyFBL
from avss_jax.sim.experiment import evaluate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _scenario(name):
    raw = read_config(os.path.join(ROOT, "configs", name))
    return C.resolve_build(raw)[1]


@pytest.fixture(scope="module")
def paper():
    return _scenario("paper.toml")


def settle_dev(sol, t0, t1):
    """The largest |y - r| on `[t0, t1)`."""
    win = (sol.t >= t0) & (sol.t < t1)
    return jnp.max(jnp.where(win, jnp.abs(sol.y - sol.y_ref), 0.0))


def _run(sc, name, rel):
    """The travel and metrics of controller `name` with `plant.ms` (and, as a config's `--set`
    does, the design model's) moved by `rel` relative. `rel` is traced: one program for every
    perturbation."""
    return _perturbed(sc.plant, sc.road, sc.controllers[name], sc.reference, sc.sim, sc.metrics, rel)


@eqx.filter_jit
def _perturbed(plant, road, ctrl, reference, sim, metrics, rel):
    plant = eqx.tree_at(lambda p: p.ms, plant, plant.ms * (1 + rel))
    if hasattr(ctrl, "model"):
        ctrl = eqx.tree_at(lambda c: c.model.ms, ctrl, ctrl.model.ms * (1 + rel))
    sol, m = evaluate(plant, road, ctrl, reference, sim, metrics)
    road_end = road.t_start + road.lam / road.V
    return sol.y, m, settle_dev(sol, road_end + 1.0, 3.5)


def test_two_dof_meets_settles_and_contracts(paper):
    y0, m, settle = _run(paper, "fbl_2dof", 0.0)
    _, pid, _ = _run(paper, "pid", 0.0)
    assert int(m["status"]) == 0
    assert bool(m["meets_requirements"]), (float(m["rise_time_s"]), float(m["overshoot_pct"]))
    assert float(m["J"]) < float(pid["J"])
    # within 1 mm of the reference from 1 s after the bump (2.5 s) to the 3.5 s step
    assert float(settle) <= 1e-3
    y14, _, _ = _run(paper, "fbl_2dof", 1e-14)
    y8, _, _ = _run(paper, "fbl_2dof", 1e-8)
    assert float(jnp.max(jnp.abs(y14 - y0))) <= 1e-9
    assert float(jnp.max(jnp.abs(y8 - y0))) <= 1e-5


def test_travel_only_fbl_is_chaotic_where_two_dof_is_not(paper):
    """The contrast the settling controller exists for: the same 1e-14 perturbation moves the
    travel-only FBL's travel by millimetres."""
    y0, _, _ = _run(paper, "fbl_tuned", 0.0)
    y14, _, _ = _run(paper, "fbl_tuned", 1e-14)
    assert float(jnp.max(jnp.abs(y14 - y0))) > 1e-4


def test_two_dof_without_reference_motion_is_the_sky_law(paper):
    """With a reference that never moves, the bounce model is never driven (`kappa` = 0, `y*` =
    0), so `fbl_2dof` with `sky_ref = 0` is `fbl_sky` with the same gains, road and all."""
    c = paper.controllers["fbl_2dof"]
    one_dof = SkyFBL(
        model=c.model, poles_re=c.poles_re, poles_im=c.poles_im, prefilter=c.prefilter, sky=c.sky
    )
    two_dof = eqx.tree_at(lambda k: k.sky_ref, c, 0.0)
    from avss_jax.model.reference import StepSequence

    flat_ref = StepSequence(times=(0.5,), levels=(0.0,))
    a = evaluate(paper.plant, paper.road, one_dof, flat_ref, paper.sim, paper.metrics)[0]
    b = evaluate(paper.plant, paper.road, two_dof, flat_ref, paper.sim, paper.metrics)[0]
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), rtol=0, atol=1e-12)


def test_bounce_model_is_the_travel_zero_dynamics(paper):
    """The model inside the controller is the design model's centre of mass on the tyre,
    `(ms + mu) z'' = -kt (z + ms/(ms + mu) y)`: driven by the plant's own travel (no road), it
    reproduces the plant's centre-of-mass velocity."""
    c = paper.controllers["fbl_2dof"]
    m = c.model
    sol = evaluate(paper.plant, C.ROADS["flat"](), c, paper.reference, paper.sim, paper.metrics)[0]
    M, q, om = m.ms + m.mu, m.ms / (m.ms + m.mu), jnp.sqrt(m.kt / (m.ms + m.mu))
    state = c.init(paper.plant, paper.sim.Ts)
    R = state["R"]

    def body(zv, y):
        e = R @ jnp.stack([zv[0] + q * y, zv[1]])
        return jnp.stack([e[0] - q * y, e[1]]), zv[1]

    # the model's velocity from the sampled travel, held over each sample
    _, v_model = jax.lax.scan(body, jnp.zeros(2), sol.y)
    v_cm = (m.ms * sol.x[:, 2] + m.mu * sol.x[:, 3]) / M
    # holding y over a 1 ms sample against a 24 rad/s bounce: agreement to ~om Ts of the motion
    scale = float(jnp.max(jnp.abs(v_cm)))
    assert scale > 1e-3
    assert float(jnp.max(jnp.abs(v_model - v_cm))) < 0.05 * scale
    assert float(om) == pytest.approx(np.sqrt(1.9e5 / 330.0))


@pytest.mark.slow
def test_two_dof_meets_across_the_speed_height_sweep():
    """Over configs/sweep_speed_height.toml (8 speeds x 8 bump heights, nominal runs),
    `fbl_2dof` meets rise <= 0.1 s and overshoot <= 5 % in at least 90 % of the rows that
    complete, with no more failed runs than `fbl`."""
    sc = _scenario("sweep_speed_height.toml")
    V, a = np.meshgrid([5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0], np.linspace(0.02, 0.16, 8))
    V, a = jnp.asarray(V.ravel()), jnp.asarray(a.ravel())

    def row(ctrl, V, a):
        road = eqx.tree_at(lambda r: (r.V, r.a), sc.road, (V, a))
        m = evaluate(sc.plant, road, ctrl, sc.reference, sc.sim, sc.metrics)[1]
        return m["status"], m["meets_requirements"]

    run = eqx.filter_jit(jax.vmap(row, in_axes=(None, 0, 0)))
    st2, meets2 = (np.asarray(v) for v in run(sc.controllers["fbl_2dof"], V, a))
    st1, meets1 = (np.asarray(v) for v in run(sc.controllers["fbl"], V, a))
    ok = st2 == 0
    assert meets2[ok].sum() >= 0.9 * ok.sum(), (meets2.sum(), ok.sum())
    assert (~ok).sum() <= (st1 != 0).sum()
    assert meets2.sum() > meets1.sum()
