"""Identification data, validation metrics and the `avss identify` CLI. Tiny sizes."""

import json

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from avss_jax.cli import main
from avss_jax.cli.identify import resolve_identify
from avss_jax.model.params import PlantParams
from avss_jax.model.schema import keys_of
from avss_jax.studies import identification as idf
from avss_jax.studies.identification import IdentifySettings
from avss_jax.studies.identification_data import excitation_signal, generate_data, multilevel_steps, prbs
from avss_jax.studies.identification_validate import correlations, normalised_fit, validate

PLANT = PlantParams(Kv=1.0, u_max=1e-3, x6_max=1e-3)
TINY = {k: key.default for k, key in keys_of(IdentifySettings).items()} | {
    "n_samples": 300,
    "max_iter": 15,
    "n_restarts": 2,
    "corr_lags": 10,
}


def test_excitation_seeded_in_range_and_held():
    a = multilevel_steps(jr.PRNGKey(3), 1000, 4e-4, 5, 20)
    b = multilevel_steps(jr.PRNGKey(3), 1000, 4e-4, 5, 20)
    np.testing.assert_array_equal(a, b)
    assert float(jnp.max(jnp.abs(a))) <= 4e-4
    runs = np.diff(np.flatnonzero(np.diff(np.asarray(a)) != 0))
    assert runs.min() >= 5 and runs.max() <= 20
    p = prbs(jr.PRNGKey(1), 1000, 3e-4, 7)
    assert set(np.unique(np.asarray(p))) == {-3e-4, 3e-4}
    assert np.all(np.diff(np.flatnonzero(np.diff(np.asarray(p)) != 0)) % 7 == 0)
    assert not np.array_equal(p, prbs(jr.PRNGKey(2), 1000, 3e-4, 7))


def test_open_loop_plays_the_sequence_and_closed_loop_holds():
    e = multilevel_steps(jr.PRNGKey(0), 200, 5e-4, 3, 9)
    d = generate_data(PLANT, e, mode="open")
    np.testing.assert_array_equal(d["u"], e)
    assert int(d["status"]) == 0
    d = generate_data(PLANT, jnp.repeat(e[:50], 4), mode="closed", hold=4)
    u = np.asarray(d["u"]).reshape(-1, 4)
    np.testing.assert_array_equal(u, u[:, :1].repeat(4, axis=1))
    assert np.max(np.abs(u)) <= PLANT.u_max


def test_fit_and_correlations():
    rng = np.random.default_rng(0)
    y = rng.standard_normal(2000)
    assert normalised_fit(y, y) == 1.0
    assert abs(normalised_fit(y, np.full_like(y, y.mean()))) < 1e-12
    c = correlations(rng.standard_normal(2000), rng.standard_normal(2000), 20)
    assert c["r_ee"][0] == pytest.approx(1.0)
    assert np.mean(np.abs(c["r_ee"][1:]) > c["band"]) < 0.2
    assert c["lags_ue"].shape == c["r_ue"].shape == (41,)
    e = rng.standard_normal(500)
    c = correlations(e, np.roll(e, 3), 5)  # u(k) = e(k-3)  ->  corr(u(k+3), e(k)) = 1
    assert c["r_ue"][list(c["lags_ue"]).index(-3)] == pytest.approx(1.0, abs=0.02)


@pytest.fixture(scope="module")
def tiny_run():
    return idf.run_identification(PLANT, TINY, key=jr.PRNGKey(0))


def test_identification_reproducible_from_seed(tiny_run):
    again = idf.run_identification(PLANT, TINY, key=jr.PRNGKey(0))
    for a, b in zip(jnp.asarray(tiny_run["result"].costs), jnp.asarray(again["result"].costs)):
        assert a == b
    np.testing.assert_array_equal(
        tiny_run["validation"]["yhat_one_step"], again["validation"]["yhat_one_step"]
    )
    other = idf.run_identification(PLANT, TINY, key=jr.PRNGKey(1))
    assert not np.array_equal(other["train"][0], tiny_run["train"][0])


def test_validation_reports_three_fits(tiny_run):
    s = tiny_run["summary"]["validation"]
    assert s["fit_increment"] < s["fit_one_step"]
    assert np.isfinite(s["fit_free_run"]) or s["fit_free_run"] == -np.inf
    assert tiny_run["summary"]["lm"]["costs"][0] > 0


def test_identify_section_is_strict():
    with pytest.raises(Exception, match=r"^identify\.foo: unknown key"):
        resolve_identify({"foo": 1}, 1e-3)
    with pytest.raises(Exception, match=r"^identify\.amplitude"):
        resolve_identify({"amplitude": 2e-3}, 1e-3)
    with pytest.raises(Exception, match=r"^identify\.n_af: expected an integer"):
        resolve_identify({"n_af": 2.5}, 1e-3)
    with pytest.raises(Exception, match=r"^identify\.mode"):
        resolve_identify({"mode": "sideways"}, 1e-3)


def test_cli_identify_writes_model_and_figures(tmp_path, capsys):
    out = tmp_path / "id"
    sets = ["identify.n_samples=300", "identify.max_iter=10", "identify.n_restarts=1"]
    rc = main(
        ["identify", "configs/identify.toml", "--out", str(out), *sum((["--set", s] for s in sets), [])]
    )
    assert rc == 0
    for f in (
        "model.eqx",
        "model.json",
        "identification.json",
        "figures/loss.png",
        "figures/one_step.png",
        "figures/free_run.png",
        "figures/residuals.png",
    ):
        assert (out / f).is_file(), f
    summary = json.loads((out / "identification.json").read_text())
    assert {"fit_one_step", "fit_increment", "fit_free_run"} <= set(summary["validation"])
    assert json.loads((out / "model.json").read_text())["config"]["Ts_model"] == 1e-3
    assert "iter" in capsys.readouterr().out  # progress shown
    rc = main(
        ["identify", "configs/identify.toml", "--out", str(tmp_path / "bad"), "--set", "identify.hold=0"]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "identify.hold" in err
    assert not (tmp_path / "bad").exists()


def test_shipped_table3_model_one_step_fit_on_fresh_data():
    from avss_jax.nn.model_io import load_model

    model = load_model("models/table3")
    settings = dict(TINY, n_samples=1500)
    d = generate_data(PLANT, excitation_signal(jr.PRNGKey(7), settings, 1500))
    v = validate(model, d["y"], d["u"], 10)
    assert v["fit_one_step"] >= 0.99  # y barely moves in 1 ms: the weak test
    assert v["fit_increment"] < v["fit_one_step"]


def test_identify_solver_from_the_section():
    """The `[identify]` section's LM settings become one `Marq` (the row Jacobian, marq's other
    defaults); `Excited` is a controller in `avss_jax.controllers`."""
    from avss_jax.controllers import AbstractController
    from avss_jax.controllers.excited import Excited
    from avss_jax.nn.lm import Marq

    solver = idf.identify_solver(dict(TINY, weight_decay=1e-4), callback_every=3)
    assert (solver.max_iter, solver.jacobian, solver.callback_every) == (15, "rows", 3)
    assert float(solver.weight_decay) == 1e-4 and float(solver.cost_tol) == float(Marq().cost_tol)
    assert issubclass(Excited, AbstractController) and Excited.__module__ == "avss_jax.controllers.excited"
