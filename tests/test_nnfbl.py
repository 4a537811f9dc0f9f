"""The NNFBL controller (eqs (44)-(48)): designed dynamics on its own model, guards, config."""

import os

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from avss_jax.cli import main
from avss_jax.config import ConfigError, resolve
from avss_jax.controllers import Measurement
from avss_jax.controllers.nnfbl import NNFBL, am_coefficients
from avss_jax.model.params import PlantParams
from avss_jax.nn.model_io import save_model
from avss_jax.nn.nniol import NNIOLModel, NNIOLStructure, Scaling

PLANT = PlantParams(Kv=1.0, u_max=1e-3, x6_max=1e-3)


def _model(structure, seed=0):
    m = NNIOLModel.init(structure, Scaling(0.0, 0.01, 0.0, 1e-3), key=jr.PRNGKey(seed))
    # g away from zero and of one sign: g_s = 1 + 0.1 tanh(...) (scaled units).
    bias = m.g.layers[-1].bias
    return type(m)(structure=m.structure, scaling=m.scaling, f=m.f, g=_with_bias(m.g, bias * 0 + 1.0))


def _with_bias(mlp, b):
    import equinox as eqx

    return eqx.tree_at(
        lambda t: (t.layers[-1].bias, t.layers[-1].weight), mlp, (b, 0.1 * mlp.layers[-1].weight)
    )


def _run_on_model(ctrl, model, r, n):
    """Close the loop around the NNIOL model itself (the ideal plant for NNFBL)."""
    s = model.structure
    state = ctrl.init(PLANT, 1e-3)
    ys, us = [0.0] * 20, [0.0] * 19  # rest history; ys[19] = y(0), us[19] = u(0) once computed
    for _ in range(n):
        y = ys[-1]
        u, state = ctrl.step(state, 0.0, Measurement(y=jnp.asarray(y), x=jnp.zeros(6), w=jnp.asarray(0.0)), r)
        us.append(float(u))
        # y(k+1) = f(y(k..), u(k+1-d-1..)) + g(..) u(k+1-d)
        k1 = len(ys)
        uu = us  # us[j] is u at index j (aligned with ys)
        pf = [ys[k1 - 1 - m] for m in range(s.n_af)] + [uu[k1 - s.delay - 1 - m] for m in range(s.n_bf - 1)]
        pg = [ys[k1 - 1 - m] for m in range(s.n_ag)] + [uu[k1 - s.delay - 1 - m] for m in range(s.n_bg - 1)]
        ys.append(float(model.f_value(jnp.asarray(pf)) + model.g_value(jnp.asarray(pg)) * uu[k1 - s.delay]))
    return np.asarray(ys[19:]), np.asarray(us[19:])


def test_am_coefficients_unity_dc_and_mapping():
    a = am_coefficients([-60.0, [-30.0, 20.0], [-30.0, -20.0]], "continuous", 1e-3)
    z = np.exp(np.array([-60, -30 + 20j, -30 - 20j]) * 1e-3)
    np.testing.assert_allclose(a, np.real(np.poly(z))[1:], rtol=1e-12)
    np.testing.assert_allclose(am_coefficients([0.5, 0.25], "discrete", 1.0), [-0.75, 0.125])


@pytest.mark.parametrize("delay", [1, 2])
def test_designed_dynamics_on_its_own_model(delay):
    s = NNIOLStructure(n_af=2, n_bf=2, n_ag=1, n_bg=2, delay=delay, hidden_f=4, hidden_g=2)
    model = _model(s)
    am = am_coefficients([0.6, 0.7], "discrete", 1.0)
    ctrl = NNFBL(model=model, am=jnp.asarray(am), g_floor=0.0, u_max=1.0, saturate=False)
    r = 0.01
    y, u = _run_on_model(ctrl, model, r, 40)
    # Am(q^-1) y(k) = Am(1) r for every k >= delay (rest history before)
    lhs = y[2:] + am[0] * y[1:-1] + am[1] * y[:-2]
    np.testing.assert_allclose(lhs[delay:], (1 + am.sum()) * r, atol=1e-12)
    assert abs(y[-1] - r) < 1e-4  # unity DC gain


def test_guards_are_counted_and_hold():
    s = NNIOLStructure()
    model = _model(s)
    am = jnp.asarray(am_coefficients([0.5, 0.5], "discrete", 1.0))
    ctrl = NNFBL(model=model, am=am, g_floor=5.0, u_max=1e-6, hold=3)
    state = ctrl.init(PLANT, 1e-3)
    us = []
    for _ in range(9):
        u, state = ctrl.step(
            state, 0.0, Measurement(y=jnp.asarray(0.0), x=jnp.zeros(6), w=jnp.asarray(0.0)), 0.02
        )
        us.append(float(u))
    c = ctrl.counters(state)
    assert int(c["n_saturated"]) == 3 and int(c["n_g_floor"]) == 3  # 3 model instants in 9 samples
    assert us[0] == us[1] == us[2] and max(map(abs, us)) <= 1e-6


def _cfg(model_file, **kw):
    return {
        "plant": {"Kv": 1.0, "u_max": 1e-3, "x6_max": 1e-3},
        "sim": {"t_final": 0.2},
        "controllers": [{"name": "nn", "kind": "nnfbl", "model_file": str(model_file), **kw}],
    }


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    d = tmp_path_factory.mktemp("m")
    save_model(d, _model(NNIOLStructure()), config={"Ts_model": 2e-3})
    return d


def test_config_errors_name_the_key(saved, tmp_path):
    cfg = resolve(_cfg(saved))
    assert cfg["controllers"][0]["poles_domain"] == "continuous"
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.model_file: .*model file missing"):
        resolve(_cfg(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.poles: continuous poles"):
        resolve(_cfg(saved, poles=[10.0]))
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.poles: discrete poles"):
        resolve(_cfg(saved, poles=[1.5], poles_domain="discrete"))
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.poles_domain"):
        resolve(_cfg(saved, poles_domain="laplace"))
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.model_file: required"):
        resolve({"controllers": [{"name": "nn", "kind": "nnfbl"}]})
    with pytest.raises(ConfigError, match=r"^controllers\.nn\.model_file: .*not a multiple"):
        resolve(_cfg(saved) | {"sim": {"t_final": 0.2, "Ts": 3e-3}})


def test_cli_corrupt_or_missing_model_exits_2_one_line(saved, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(saved, bad)
    data = (bad / "model.eqx").read_bytes()
    (bad / "model.eqx").write_bytes(data[: len(data) // 2])
    for target in (bad, tmp_path / "missing"):
        toml = tmp_path / "c.toml"
        toml.write_text(f'[[controllers]]\nname = "nn"\nkind = "nnfbl"\nmodel_file = "{target}"\n')
        rc = main(["run", str(toml), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "\n" not in err
        assert "controllers.nn.model_file" in err and str(target.name) in err
    assert not (tmp_path / "out").exists()


def test_shipped_models_run_reproducibly():
    import tomllib

    from avss_jax.config import absolutize_paths, build
    from avss_jax.sim.simulate import simulate_jit

    with open("configs/paper.toml", "rb") as f:
        raw = absolutize_paths(tomllib.load(f), os.path.abspath("configs"))  # as avss run does
    raw["controllers"] = [c for c in raw["controllers"] if c["kind"] == "nnfbl"]
    assert {c["name"] for c in raw["controllers"]} == {"nnfbl", "nnfbl_rich"}
    raw["sim"]["t_final"] = 0.7
    scen = build(resolve(raw))
    for ctrl in scen.controllers.values():
        assert os.path.isdir("models")
        a = simulate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim)
        b = simulate_jit(scen.plant, scen.road, ctrl, scen.reference, scen.sim)
        np.testing.assert_array_equal(a.y, b.y)
        assert int(a.status) == 0
