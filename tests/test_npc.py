"""NN predictive control on the NNIOL model: the per-sample optimisation against
scipy.optimize, vmap against a loop, config and model-file refusals, the paper-config claim."""

import os
import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from helpers import tree_close_scaled

from avss_jax.cli import main
from avss_jax.config import ConfigError, build, resolve
from avss_jax.controllers import Measurement
from avss_jax.controllers.npc import one_step
from avss_jax.model.params import PlantParams
from avss_jax.model.reference import StepSequence
from avss_jax.sim.simulate import simulate
from avss_jax.sim.simulator import Simulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = os.path.join(ROOT, "models", "rich")
PLANT = PlantParams(Kv=1.0, u_max=1e-3, x6_max=1e-3)


def _cfg(**over):
    c = {"name": "npc", "kind": "npc", "model_file": MODEL, "horizon": 8, "rho": 10.0, "ref_pole": 60.0}
    c.update(over)
    return {"plant": {"Kv": 1.0, "u_max": 1e-3, "x6_max": 1e-3}, "sim": {"t_final": 0.8}, "controllers": [c]}


@pytest.fixture(scope="module")
def scen():
    return build(resolve(_cfg()))


def _replay_states(ctrl, y, r, ks):
    """The controller state before sample k for each k in ks, by replaying the measured travel
    and the reference (the NPC state depends on these only, so this is the closed loop's state)."""

    def body(state, kyr):
        m = Measurement(y=kyr[1], x=jnp.zeros(6), w=jnp.zeros(()))
        return ctrl.step(state, kyr[0] * 1e-3, m, kyr[2])[1], state

    n = max(ks) + 1
    _, states = jax.jit(lambda y, r: jax.lax.scan(body, ctrl.init(PLANT, 1e-3), (jnp.arange(n), y, r)))(
        jnp.asarray(y[:n]), jnp.asarray(r[:n])
    )
    return {k: jax.tree.map(lambda a: a[k], states) for k in ks}


@pytest.fixture(scope="module")
def closed_loop(scen):
    return simulate(scen.plant, scen.road, scen.controllers["npc"], scen.reference, scen.sim)


def test_solve_matches_scipy(scen, closed_loop):
    """At model instants of the closed loop (during the rise, at the valve limit, settling), the
    NPC's warm-started LM passes (the configured 5) reach the box-constrained optimum that
    scipy.optimize (L-BFGS-B, converged, from the NPC's start and from zero) finds on the same
    model, state and criterion: cost within 1 %."""
    ctrl = scen.controllers["npc"]
    sol = closed_loop
    ks = [500, 540]  # model instants (hold = 20): the step at 0.5 s, and during the rise
    states = _replay_states(ctrl, np.asarray(sol.y), np.asarray(sol.y_ref), ks)
    r = 0.02
    # One compilation each for every instant and start (the controller is an argument).
    cost = eqx.filter_jit(lambda c, U, *a: c.cost(U, *a))
    grad = eqx.filter_jit(lambda c, U, *a: jax.grad(lambda U: c.cost(U, *a))(U))
    solve = eqx.filter_jit(lambda c, *a: c.solve(*a))
    for k, st in states.items():
        y = np.asarray(sol.y)[k]
        dhat = y - one_step(ctrl.model, st["y_hist"], st["u_hist"])
        y_hist = jnp.concatenate([jnp.asarray(y)[None], st["y_hist"][:-1]])
        U0 = jnp.concatenate([st["U"][1:], st["U"][-1:]])
        U, J, _ = solve(ctrl, U0, y_hist, st["u_hist"], r, dhat)
        np.testing.assert_allclose(float(J), float(ctrl.cost(U, y_hist, st["u_hist"], r, dhat)), rtol=1e-12)

        args = (y_hist, st["u_hist"], r, dhat)
        best = np.inf
        for start in (np.asarray(U0), np.zeros(ctrl.horizon)):
            res = scipy.optimize.minimize(
                lambda v: float(cost(ctrl, jnp.asarray(v) * 1e-3, *args)),
                start / 1e-3,
                jac=lambda v: np.asarray(grad(ctrl, jnp.asarray(v) * 1e-3, *args)) * 1e-3,
                method="L-BFGS-B",
                bounds=[(-1.0, 1.0)] * ctrl.horizon,
                options={"ftol": 1e-14, "gtol": 1e-12, "maxiter": 500},
            )
            best = min(best, res.fun)
        assert float(J) <= 1.01 * best + 1e-12, (k, float(J), best)
        assert np.all(np.abs(np.asarray(U)) <= 1e-3 * (1 + 1e-12))


def test_vmap_equals_loop():
    """A batch over rho and the plant mass equals the single runs: a 5 mm step (valve off its
    limit), 0.4 s, to 1e-6 of each signal's scale: the batched and single LM solves round
    differently (1e-12 in u) and the loop amplifies that (measured 1e-9..1e-8 relative)."""
    scen = build(resolve(_cfg(horizon=3)))  # a short horizon: the claim is about batching
    ctrl = scen.controllers["npc"]
    rhos = jnp.asarray([10.0, 100.0, 300.0])
    ms = jnp.asarray([280.0, 290.0, 300.0])

    def run(rho, m):
        c = eqx.tree_at(lambda c: c.rho, ctrl, rho)
        p = eqx.tree_at(lambda p: p.ms, scen.plant, m)
        return simulate(p, scen.road, c, StepSequence([0.1], [0.005]), Simulator(t_final=0.3))

    batch = eqx.filter_jit(jax.vmap(run))(rhos, ms)
    one = eqx.filter_jit(run)
    for i in range(3):
        single = one(rhos[i], ms[i])
        assert tree_close_scaled(jax.tree.map(lambda a: a[i], batch.x), single.x, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(batch.u[i]), np.asarray(single.u), rtol=0, atol=1e-6 * 1e-3)


def test_tracks_on_a_short_horizon(closed_loop):
    """The first 2 cm step (before the bump) rises within 0.1 s on the exact plant."""
    y, t = np.asarray(closed_loop.y), np.asarray(closed_loop.t)
    t90 = t[np.argmax(y >= 0.018)]
    t10 = t[np.argmax(y >= 0.002)]
    assert int(closed_loop.status) == 0 and t90 - t10 <= 0.1


@pytest.mark.parametrize(
    "over, key",
    [
        ({"horizon": 0}, "controllers.npc.horizon"),
        ({"n_iter": -1}, "controllers.npc.n_iter"),
        ({"rho": -1.0}, "controllers.npc.rho"),
        ({"ref_pole": -1.0}, "controllers.npc.ref_pole"),
        ({"horizon": 2.5}, "controllers.npc.horizon"),
        ({"model_file": "/nonexistent/model"}, "controllers.npc.model_file"),
        ({"typo": 1}, "controllers.npc.typo"),
    ],
)
def test_bad_config_names_the_key(over, key):
    with pytest.raises(ConfigError, match=f"^{key.replace('.', '[.]')}"):
        resolve(_cfg(**over))


def test_corrupt_model_file_refused_in_one_line(tmp_path, capsys):
    bad = tmp_path / "model"
    shutil.copytree(MODEL, bad)
    data = bytearray((bad / "model.eqx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "model.eqx").write_bytes(bytes(data))
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[sim]\nt_final = 0.05\n[[controllers]]\nname = "npc"\nkind = "npc"\nmodel_file = "{bad}"\n'
    )
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1 and err[0].startswith("avss: error: controllers.npc.model_file:") and "sha256" in err[0]
    )
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_paper_config_npc_meets_in_every_member():
    """configs/paper.toml's npc meets rise <= 0.1 s and overshoot <= 5 % on the exact plant in the
    nominal run and in every member of the config's 1e-9 ensemble, with J below the Table 2 PID's."""
    import tomllib

    from avss_jax.config import absolutize_paths
    from avss_jax.sim.ensemble import evaluate_members, perturb
    from avss_jax.sim.experiment import evaluate_jit

    path = os.path.join(ROOT, "configs", "paper.toml")
    with open(path, "rb") as f:
        cfg = resolve(absolutize_paths(tomllib.load(f), os.path.dirname(path)))
    sc = build(cfg)
    ens = cfg["ensemble"]
    plants, x0 = perturb(sc.plant, ens["n"], ens["rel"], ens["seed"])
    _, pid = evaluate_jit(sc.plant, sc.road, sc.controllers["pid"], sc.reference, sc.sim, sc.metrics)
    _, m = evaluate_jit(sc.plant, sc.road, sc.controllers["npc"], sc.reference, sc.sim, sc.metrics)
    mm = evaluate_members(plants, x0, sc.road, sc.controllers["npc"], sc.reference, sc.sim, sc.metrics)
    assert bool(m["meets_requirements"]) and bool(np.all(mm["meets_requirements"]))
    assert float(np.max(mm["J"])) < float(pid["J"])
