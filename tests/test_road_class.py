"""The ISO 8608 roughness `road.Gd0` as a traced sweep axis, the road-class sweep config,
its ratio-to-passive summary and the comfort-against-road-holding scatter.

One sweep of the shipped config on a 50 ms horizon (one chunk) keeps this file quick.
"""

from __future__ import annotations

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

from avss_jax import cli
from avss_jax.model.roads import ISO8608, ISO8608_CLASSES, iso8608_class_of
from avss_jax.studies import sweep as S

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, "configs", "sweep_road_class.toml")

ISO = {
    "road": {"kind": "iso8608", "road_class": "C", "V": 20.0},
    "sim": {"t_final": 0.05},
    "controllers": [{"name": "passive", "kind": "passive"}],
}


def _write(path, raw) -> str:
    with open(path, "wb") as f:
        tomli_w.dump(raw, f)
    return str(path)


def test_gd0_is_the_class_mean_and_scales_the_road():
    key = jax.random.key(3)
    t = jnp.linspace(0.0, 5.0, 501)
    for c, g in ISO8608_CLASSES.items():
        a = ISO8608.make(c, 20.0, key=key)
        b = ISO8608.make("A", 20.0, key=key, Gd0=g)  # Gd0 replaces the class's mean
        np.testing.assert_array_equal(np.asarray(jax.vmap(a)(t)), np.asarray(jax.vmap(b)(t)))
        assert iso8608_class_of(g) == c
        assert iso8608_class_of(1.99 * g) == iso8608_class_of(0.51 * g) == c
        assert iso8608_class_of(0.49 * g) == ("A" if c == "A" else chr(ord(c) - 1))
    assert iso8608_class_of(2 * ISO8608_CLASSES["H"]) is None
    w1 = jax.vmap(ISO8608.make("C", 20.0, key=key, Gd0=1e-4))(t)
    w4 = jax.vmap(ISO8608.make("C", 20.0, key=key, Gd0=4e-4))(t)
    np.testing.assert_allclose(np.asarray(w4), 2 * np.asarray(w1), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError):
        ISO8608.make("C", 20.0, key=key, Gd0=0.0)


@pytest.mark.parametrize(
    "value, message",
    [
        (0.0, "must be in (0, 1] m^3"),
        (-1e-4, "must be in (0, 1] m^3"),
        (256.0, "must be in (0, 1] m^3"),  # 256e-6 typed in 1e-6 m^3
        ("C", "expected a number"),
    ],
)
def test_bad_gd0_exits_2_with_one_line(value, message, tmp_path, capsys):
    raw = {**ISO, "road": {**ISO["road"], "Gd0": value}}
    out = tmp_path / "out"
    assert cli.main(["run", _write(tmp_path / "c.toml", raw), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("avss: error: road.Gd0: ") and message in err, err
    assert not out.exists()


def test_bad_gd0_in_a_sweep_grid_exits_2(tmp_path, capsys):
    raw = {**ISO, "sweep": {"mode": "grid", "grid": {"road.Gd0": [1.6e-5, 2.0]}}}
    out = tmp_path / "out"
    assert cli.main(["sweep", _write(tmp_path / "c.toml", raw), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("avss: error: sweep.grid.road.Gd0: value 2.0 is invalid: road.Gd0: "), err
    # a bump has no roughness: the key is unknown there
    raw = {"sim": {"t_final": 0.05}, "sweep": {"mode": "grid", "grid": {"road.Gd0": [1.6e-5]}}}
    assert cli.main(["sweep", _write(tmp_path / "b.toml", raw), "--out", str(out)]) == 2
    assert "sweep.grid.road.Gd0: unknown key" in capsys.readouterr().err


def test_gd0_x_v_grid_ratio_to_passive_and_scatter(tmp_path):
    """A 2 x 2 grid of roughness x speed with passive and PID (the default suite's fast case):
    Gd0 is traced (the plan finds the road leaf it sets), ratio_to_passive is in summary.json,
    the comfort heatmaps and the scatter are written."""
    raw = {
        **ISO,
        "controllers": [{"name": "passive", "kind": "passive"}, {"name": "pid", "kind": "pid"}],
        "sweep": {"mode": "grid", "grid": {"road.Gd0": [6.4e-5, 1.024e-3], "road.V": [10.0, 30.0]}},
    }
    cfg = cli.read_config(_write(tmp_path / "c.toml", raw))
    plan = S.plan_sweep(cfg)
    assert plan.n_scenarios == 4 and all(len(s) == 1 for s in plan.slots["pid"])
    out = tmp_path / "out"
    assert cli.main(["sweep", str(tmp_path / "c.toml"), "--out", str(out)]) == 0
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    passive = {(float(r["road.Gd0"]), float(r["road.V"])): r for r in rows if r["controller"] == "passive"}
    pid = {(float(r["road.Gd0"]), float(r["road.V"])): r for r in rows if r["controller"] == "pid"}
    for v in (10.0, 30.0):  # 16x the roughness: a rougher ride
        assert float(passive[1.024e-3, v]["body_acc_wk_rms"]) > float(passive[6.4e-5, v]["body_acc_wk_rms"])
    ratio = json.loads((out / "summary.json").read_text())["ratio_to_passive"]
    r = [float(pid[k]["body_acc_wk_rms"]) / float(passive[k]["body_acc_wk_rms"]) for k in sorted(pid)]
    e = ratio["pid"]["body_acc_wk_rms"]
    assert e["n"] == 4 and e["n_below_1"] == sum(x < 1 for x in r)
    np.testing.assert_allclose([e["min"], e["median"], e["max"]], [min(r), np.median(r), max(r)], rtol=1e-12)
    assert ratio["passive"]["tyre_load_rms_ratio"]["max"] == 1.0
    figs = set(os.listdir(out / "figures"))
    expected = {"comfort_scatter.png", "heatmap_body_acc_wk_rms.png", "heatmap_tyre_load_rms_ratio.png"}
    assert expected <= figs
    assert os.path.getsize(out / "figures" / "comfort_scatter.png") > 10_000


@pytest.mark.slow
def test_road_class_sweep_smoke(tmp_path):
    """The shipped config on a 50 ms horizon: class x V, every controller, Gd0 traced (the plan
    finds it sets the road's leaf), ratio_to_passive in summary.json, the scatter written."""
    plan = S.plan_sweep(cli.read_config(CONFIG))
    assert plan.n_scenarios == 20 and plan.keys == ("road.Gd0", "road.V")
    assert plan.controllers == ("passive", "pid", "fbl", "fbl_sky")
    out = tmp_path / "out"
    args = ["sweep", CONFIG, "--out", str(out), "--set", "sim.t_final=0.05", "--chunk-size", "20"]
    assert cli.main(args) == 0
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 80
    gd0 = sorted({float(r["road.Gd0"]) for r in rows})
    assert gd0 == [1.6e-5, 6.4e-5, 2.56e-4, 1.024e-3]
    # the passive car's weighted body acceleration grows with the roughness at every speed
    for v in (10.0, 20.0, 30.0):
        aw = [
            float(r["body_acc_wk_rms"])
            for g in gd0
            for r in rows
            if r["controller"] == "passive" and float(r["road.V"]) == v and float(r["road.Gd0"]) == g
        ]
        assert np.all(np.diff(aw) > 0), (v, aw)
    summary = json.loads((out / "summary.json").read_text())
    ratio = summary["ratio_to_passive"]
    assert ratio["reference"] == "passive" and set(ratio) == {"reference", *plan.controllers}
    assert ratio["passive"]["body_acc_wk_rms"]["median"] == 1.0
    for name in ("pid", "fbl", "fbl_sky"):
        e = ratio[name]["body_acc_wk_rms"]
        ok = [r for r in rows if r["controller"] in (name, "passive") and r["status"] == "ok"]
        if e["n"]:
            assert e["min"] <= e["median"] <= e["max"] and 0 <= e["n_below_1"] <= e["n"] <= 20
        assert e["n"] <= len(ok)
    for metric in ("body_acc_wk_rms", "tyre_load_rms_ratio"):
        assert metric in summary["controllers"]["pid"]["metrics"]
    figs = set(os.listdir(out / "figures"))
    expected = {"comfort_scatter.png", "heatmap_body_acc_wk_rms.png", "heatmap_tyre_load_rms_ratio.png"}
    assert expected <= figs and "heatmap_J.png" in figs
    assert os.path.getsize(out / "figures" / "comfort_scatter.png") > 10_000
