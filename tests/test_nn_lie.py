"""NN feedback linearisation of the continuous plant: the committed networks against the exact
(closed-form) Lie derivatives on held-out states, vmap against a loop, model-file refusals."""

import json
import os
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_close_scaled

from avss_jax.cli import main
from avss_jax.config import build, resolve
from avss_jax.model.reference import StepSequence
from avss_jax.nn.model_io_lie import ModelFileError, load_lie, save_lie
from avss_jax.nn.nn_lie import fit_report
from avss_jax.sim.simulate import simulate
from avss_jax.sim.simulator import Simulator
from avss_jax.studies.lie_data import lie_targets

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = os.path.join(ROOT, "models", "lie")


@pytest.fixture(scope="module")
def scen():
    c = {"name": "nn", "kind": "nnfbl_continuous", "model_file": MODEL}
    return build(resolve({"plant": {"Kv": 1.0, "u_max": 1e-3, "x6_max": 1e-3}, "controllers": [c]}))


def test_fit_against_autodiff_lie_derivatives(scen):
    """Held-out states (the exact FBL through a bump the networks never saw, V = 27 m/s,
    a = 9 cm): the relative fits are those recorded at training (models/lie/model.json), stated
    here as measured: Lf^4 h is not fitted (1 - NRMSE < 0: the damper's sqrt|v| spikes dominate
    its variance, docs/identification.md#lie-networks), Lg Lf^3 h to 1 - NRMSE ~ 0.7 with a
    median relative error of ~5 %."""
    from avss_jax.studies.lie_data import closed_loop_states

    nets = load_lie(MODEL)
    import dataclasses

    short = dataclasses.replace(scen, sim=Simulator(t_final=2.0))
    X = closed_loop_states(short, [27.0], [0.09], [-75.0] * 4, 80.0)[0, ::4]
    L, G = lie_targets(X, scen.model)
    fit = fit_report(nets, X, np.asarray(L[:, 4]), np.asarray(G))
    assert fit["g_median_rel"] < 0.2 and fit["g_fit"] > 0.3, fit
    # the stated failure, pinned: a fit that passes updates docs/identification.md#lie-networks
    assert fit["f_fit"] < 0.5, fit
    with open(os.path.join(MODEL, "model.json")) as f:
        recorded = json.load(f)["config"]["held_out_fit"]
    assert recorded["g_median_rel"] < 0.2 and recorded["f_fit"] < 0.5


def test_vmap_equals_loop(scen):
    """The control law vmapped over states and references equals a loop of single calls (1e-12),
    and a short closed-loop batch over the plant mass equals single runs (50 ms, before the loop
    saturates: this network pair saturates the valve within a few ms of a step, and from there the
    loop is chaotic and batched and single runs part at rounding level, docs/model.md#chaos)."""
    from avss_jax.controllers import Measurement

    ctrl = scen.controllers["nn"]
    st = ctrl.init(scen.plant, 1e-3)
    key = jax.random.key(3)
    xs = jax.random.normal(key, (8, 6)) * jnp.asarray([0.01, 0.01, 0.1, 0.1, 1e6, 1e-4])
    rs = jnp.linspace(-0.02, 0.02, 8)

    def law(x, r):
        return ctrl.step(st, 0.0, Measurement(y=x[1] - x[0], x=x, w=jnp.zeros(())), r)[0]

    batch = jax.jit(jax.vmap(law))(xs, rs)
    single = jax.jit(law)
    for i in range(8):
        np.testing.assert_allclose(float(batch[i]), float(single(xs[i], rs[i])), rtol=1e-12, atol=1e-18)
    ms = jnp.asarray([280.0, 290.0, 300.0])

    def run(m):
        p = eqx.tree_at(lambda p: p.ms, scen.plant, m)
        return simulate(p, scen.road, ctrl, StepSequence([0.01], [0.005]), Simulator(t_final=0.05))

    many = eqx.filter_jit(jax.vmap(run))(ms)
    one = eqx.filter_jit(run)
    for i in range(3):
        assert tree_close_scaled(jax.tree.map(lambda a: a[i], many.x), one(ms[i]).x, rtol=1e-9)


def test_round_trip(tmp_path):
    nets = load_lie(MODEL)
    save_lie(tmp_path / "m", nets)
    again = load_lie(tmp_path / "m")
    x = jnp.asarray([0.01, 0.0, 0.1, -0.1, 1e5, 1e-5])
    assert float(again.lf4h(x)) == float(nets.lf4h(x)) and float(again.lglf3h(x)) == float(nets.lglf3h(x))


@pytest.mark.parametrize("damage", ["flip", "truncate", "kind", "scaling"])
def test_corrupt_model_file_refused_in_one_line(tmp_path, capsys, damage):
    bad = tmp_path / "model"
    shutil.copytree(MODEL, bad)
    if damage in ("flip", "truncate"):
        data = bytearray((bad / "model.eqx").read_bytes())
        if damage == "flip":
            data[len(data) // 2] ^= 0xFF
        else:
            data = data[: len(data) // 2]
        (bad / "model.eqx").write_bytes(bytes(data))
    else:
        side = json.loads((bad / "model.json").read_text())
        if damage == "kind":
            side["kind"] = "NNIOLModel"
        else:
            side["scaling"]["x_std"][2] = -1.0
        (bad / "model.json").write_text(json.dumps(side))
    with pytest.raises(ModelFileError):
        load_lie(bad)
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        '[sim]\nt_final = 0.05\n[[controllers]]\nname = "nn"\n'
        f'kind = "nnfbl_continuous"\nmodel_file = "{bad}"\n'
    )
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("avss: error: controllers.nn.model_file:"), err
    assert not (tmp_path / "out").exists()
