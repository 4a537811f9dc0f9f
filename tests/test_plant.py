"""The plant against an independent SciPy oracle, its linearisation, and the smooth terms."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import ORACLE_TRAVEL_ATOL, scipy_open_loop

import avss_jax as av
from avss_jax.model.plant import drift, linearise, signed_sqrt, smooth_abs, smooth_sign


@pytest.mark.parametrize(
    "sets, oracle",
    [
        ([], {}),
        (["road.V=25.0", "road.a=0.08", "plant.ms=350.0"], {"V": 25.0, "a": 0.08, "p": {"ms": 350.0}}),
    ],
)
def test_open_loop_cli_matches_scipy(tmp_path, sets, oracle):
    """`avss run configs/open_loop.toml` (exact plant) against solve_ivp: travel error <= 1e-6 m."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "avss_jax.cli", "run", "configs/open_loop.toml", "--out", str(out)]
    for s in sets:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, capture_output=True)
    for f in [
        "config.toml",
        "trajectories.npz",
        "metrics.json",
        "figures/road.png",
        "figures/travel.png",
        "figures/control.png",
    ]:
        assert (out / f).is_file(), f
    d = np.load(out / "trajectories.npz")
    assert set(d.files) >= {"t", "w", "y_ref", "passive.x", "passive.y", "passive.u"}
    assert d["passive.x"].shape == (5000, 6)
    X = scipy_open_loop(d["t"], **oracle)
    err = np.abs((X[:, 1] - X[:, 0]) - d["passive.y"]).max()
    assert err <= ORACLE_TRAVEL_ATOL, err
    assert np.abs(d["passive.y"]).max() > 1e-3  # the bump really moved it
    assert json.loads((out / "metrics.json").read_text())["passive"]["status"] == "ok"


def test_open_loop_bump_peak():
    """Consistent sign (`docs/model.md#actuator-sign`): the open-loop bump response peaks at about
    5.6 mm near t = 1.58 s."""
    s = av.simulate_jit(av.PlantParams(), av.Bump(), av.OpenLoop(), av.StepSequence())
    k = int(np.argmax(np.abs(s.y)))
    assert abs(float(s.y[k]) - 5.6e-3) < 0.1e-3
    assert abs(float(s.t[k]) - 1.58) < 0.02


def test_linearisation_eigenvalues():
    """Consistent sign, linear spring/damper: the eigenvalues of `docs/model.md#actuator-sign` within 1 %."""
    ev = np.linalg.eigvals(np.asarray(linearise(av.PlantParams(bs_nl=0.0, bs_sym=0.0))))
    expected = [-10.4 + 385.9j, -10.4 - 385.9j, -0.02 + 23.7j, -0.02 - 23.7j, -30.0]
    for e in expected:
        d = np.min(np.abs(ev - e))
        assert d <= 0.01 * abs(e), (e, ev)
    # the remaining eigenvalue is the (near-)zero one: |lambda| << every other mode
    rest = [v for v in ev if np.min(np.abs(np.asarray(expected) - v)) > 0.01 * abs(v) + 1e-9]
    assert len(rest) == 1 and abs(rest[0]) < 0.01
    assert np.all(ev.real < 0)  # stable


def test_printed_sign_is_unstable():
    """The sign as printed (-A x5 on the body) gives the +363 rad/s eigenvalue: we pin our fix."""

    def printed(x, p):
        f = drift(x, p)
        act = p.A * x[4]
        return f.at[2].add(-2 * act / p.ms).at[3].add(2 * act / p.mu)

    J = jax.jacfwd(printed)(jnp.zeros(6), av.PlantParams(bs_nl=0.0, bs_sym=0.0))
    ev = np.linalg.eigvals(np.asarray(J))
    assert np.max(ev.real) == pytest.approx(363, rel=0.01)


def test_phi_is_the_orifice_product():
    p = av.PlantParams()
    x = jnp.array([0.0, 0.0, 0.0, 0.0, 2e6, 1e-4])
    f5 = drift(x, p)[4]
    phi = np.sqrt(float(p.Ps) - 2e6)
    assert float(f5) == pytest.approx(float(p.gamma) * phi * 1e-4 - 2e6, rel=1e-12)


def test_smooth_terms_limits_and_derivatives():
    v = jnp.linspace(-1, 1, 2001)
    for eps in (1e-3, 1e-6):
        assert np.max(np.abs(smooth_abs(v, eps) - jnp.abs(v))) <= eps
        assert np.max(np.abs(signed_sqrt(v, eps) - jnp.sign(v) * jnp.sqrt(jnp.abs(v)))) <= 2 * eps**0.5
    # eps = 0 is exact, and the derivatives at the kink stay finite (double where)
    assert float(smooth_abs(jnp.array(-0.3), 0.0)) == 0.3
    assert float(signed_sqrt(jnp.array(-0.25), 0.0)) == -0.5
    assert float(smooth_sign(jnp.array(-2.0), 0.0)) == -1.0
    for fn in (smooth_abs, signed_sqrt, smooth_sign):
        for eps in (0.0, 1e-3):
            g = jax.grad(lambda z, fn=fn, eps=eps: fn(z, jnp.asarray(eps)))(jnp.array(0.0))
            assert np.isfinite(float(g))
    # smooth signed sqrt: derivative at 0 is 1/sqrt(eps), finite
    g = jax.grad(lambda z: signed_sqrt(z, 1e-4))(0.0)
    assert float(g) == pytest.approx(100.0)


def test_parameter_validation():
    with pytest.raises(ValueError, match="ms"):
        av.PlantParams(ms=-1.0)
    with pytest.raises(ValueError, match="tau"):
        av.PlantParams(tau=0.0)
    with pytest.raises(ValueError, match="eps_v"):
        av.PlantParams(eps_v=float("nan"))


def test_roads():
    b = av.Bump()
    t = jnp.linspace(0, 5, 5001)
    w = jax.vmap(b)(t)
    paper = jnp.where((t >= 1.25) & (t <= 1.5), 0.055 * (1 - jnp.cos(2 * jnp.pi * 30 * t / 7.5)), 0.0)
    assert np.max(np.abs(w - paper)) < 1e-12  # identical to eq (5) at the paper's values
    assert float(jnp.max(w)) == pytest.approx(0.11)
    b2 = av.Bump(V=15.0)  # one clean period lam/V = 0.5 s at another speed
    assert float(b2(1.25 + 0.25)) == pytest.approx(0.11)
    assert float(b2(1.25 + 0.5 + 1e-9)) == 0.0
    r = av.ISO8608.make("C", 20.0, key=jax.random.key(0))
    wr = np.asarray(jax.vmap(r)(t))
    assert float(r(0.0)) == 0.0 and np.all(np.isfinite(wr))
    # class D has 4x the PSD of class C: twice the RMS, same seed
    rd = av.ISO8608.make("D", 20.0, key=jax.random.key(0))
    ratio = np.std(np.asarray(jax.vmap(rd)(t))[600:]) / np.std(wr[600:])
    assert ratio == pytest.approx(2.0, rel=1e-9)
    assert float(av.Step(0.02, 1.0)(1.5)) == 0.02
    assert float(av.Sine(0.01, 1.0)(0.25)) == pytest.approx(0.01)


def test_vectorisable_roots_keep_the_bits_of_the_plain_form(monkeypatch):
    """`signed_sqrt` and `smooth_terms_derivatives` are written so that XLA leaves no scalar
    `rsqrt` call in their loops; evaluated and differentiated (forward, reverse, second
    order, inside the plant's vector field) they give the bits of the plain `v / sqrt(sqrt(.))`
    and `1 / sqrt(.)` they replace (each helper's `.plain`, which the monkeypatch swaps back in)."""
    import avss_jax.model.plant as P

    rng = np.random.default_rng(0)
    v = jnp.asarray(np.concatenate([rng.normal(0, 1, 500) * 10.0 ** rng.integers(-8, 7, 500), [0.0, -0.0]]))
    X = jnp.asarray(rng.normal(size=(256, 6)) * np.array([0.01, 0.01, 0.3, 0.5, 3e6, 5e-4]))
    T = jnp.asarray(rng.normal(size=(256, 6)))

    def outputs():
        out = []
        for eps in (0.0, 0.05):
            p = av.PlantParams(eps_v=eps, eps_p=eps * 1e5)
            terms = lambda x: jnp.stack(P.smooth_terms_derivatives(x, eps))  # noqa: E731
            for f in (lambda x: P.signed_sqrt(x, eps), terms):
                out += [jax.jit(f)(v), jax.jit(lambda x, f=f: jax.jvp(f, (x,), (jnp.ones_like(x),)))(v)]
            out.append(jax.jit(jax.vmap(jax.grad(jax.grad(lambda x: P.signed_sqrt(x, eps)))))(v))
            vf = lambda x, p=p: P.vector_field(0.3, x, (p, av.Bump(), 5e-4))  # noqa: E731
            out.append(jax.jit(jax.vmap(vf))(X))
            out.append(jax.jit(jax.vmap(lambda x, t: jax.jvp(vf, (x,), (t,))))(X, T))
            nested = lambda x, t: jax.jvp(lambda y: jax.jvp(vf, (y,), (t,))[1], (x,), (t,))  # noqa: E731
            out.append(jax.jit(jax.vmap(nested))(X, T))
            out.append(jax.jit(jax.vmap(jax.grad(lambda x: jnp.sum(vf(x) ** 2))))(X))
        return jax.tree.leaves(out)

    new = outputs()
    # what it is for: no scalar rsqrt call left in the compiled vector field
    hlo = jax.jit(P.vector_field).lower(0.1, X[0], (av.PlantParams(), av.Bump(), 5e-4)).compile().as_text()
    assert "rsqrt(" not in hlo and "sqrt(" in hlo
    monkeypatch.setattr(P, "_over_quartic_root", P._over_quartic_root.plain)
    monkeypatch.setattr(P, "_inverse_sqrt", P._inverse_sqrt.plain)
    for a, b in zip(new, outputs(), strict=True):
        np.testing.assert_array_equal(a, b)
