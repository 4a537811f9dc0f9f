"""The config schema is the Modules' own: a new field on a Module is, with no other
change, a key that TOML reads, `--set` overrides, a sweep varies and `__check_init__` validates.

The test adds a field to a subclass of `PlantParams` and puts the subclass where `PlantParams`
is (`config.SECTIONS`), which is what editing `PlantParams` itself does.
"""

from __future__ import annotations

import equinox as eqx
import pytest
from jaxtyping import Array, Float

from avss_jax import cli, config
from avss_jax.model import schema
from avss_jax.model.params import PlantParams, _f, check_nonnegative
from avss_jax.studies.sweep import plan_sweep


class PlantPlus(PlantParams):
    """`PlantParams` with one more field, as a developer would add it."""

    k_stop: Float[Array, ""] = eqx.field(converter=_f, default=0.0)

    def __check_init__(self):
        check_nonnegative(self, ("k_stop",))


@pytest.fixture
def plus(monkeypatch):
    monkeypatch.setitem(config.SECTIONS, "plant", PlantPlus)
    monkeypatch.setitem(config.SECTIONS, "model", PlantPlus)


def _cfg(tmp_path, text, name="c"):
    p = tmp_path / f"{name}.toml"
    ctrls = '[[controllers]]\nname = "pid"\nkind = "pid"\n[[controllers]]\nname = "fbl"\nkind = "fbl"\n'
    p.write_text('[road]\nkind = "bump"\n' + ctrls + text)
    return str(p)


def test_a_new_module_field_is_a_config_key(plus, tmp_path):
    path = _cfg(tmp_path, "[plant]\nk_stop = 5.0\n")
    cfg, scen = cli.read_config(path, scenario=True)
    assert cfg["plant"]["k_stop"] == 5.0
    assert isinstance(scen.plant, PlantPlus) and float(scen.plant.k_stop) == 5.0
    assert float(scen.model.k_stop) == 5.0  # the design model follows the plant
    # the default, written once on the field
    assert cli.read_config(_cfg(tmp_path, "", "defaults"))["plant"]["k_stop"] == 0.0
    # --set
    cfg, scen = cli.read_config(path, ["plant.k_stop=7.5"], scenario=True)
    assert cfg["plant"]["k_stop"] == 7.5 and float(scen.plant.k_stop) == 7.5
    cfg, scen = cli.read_config(path, ["model.k_stop=2.0"], scenario=True)
    assert float(scen.plant.k_stop) == 5.0 and float(scen.model.k_stop) == 2.0
    # validated by the field's own __check_init__, the message naming the key
    with pytest.raises(config.ConfigError, match=r"^plant\.k_stop: must be finite and >= 0, got -1\.0"):
        cli.read_config(path, ["plant.k_stop=-1"])
    with pytest.raises(config.ConfigError, match=r"^plant\.k_stop: expected a number"):
        cli.read_config(path, ["plant.k_stop='stiff'"])
    with pytest.raises(config.ConfigError, match=r"^plant\.k_stpo: unknown key"):
        cli.read_config(path, ["plant.k_stpo=1"])
    cls, name = config.key_class(cfg, "plant.k_stop")
    assert cls is PlantPlus and schema.keys_of(cls)[name].kind is float


def test_a_new_module_field_is_sweepable(plus, tmp_path):
    path = _cfg(tmp_path, '[sweep]\nmode = "grid"\n[sweep.grid]\n"plant.k_stop" = [0.0, 1.0, 2.0]\n')
    plan = plan_sweep(cli.read_config(path))
    assert plan.keys == ("plant.k_stop",) and plan.n_scenarios == 3
    # the plant's leaf, and for the FBL also its design model's
    assert len(plan.slots["pid"][0]) == 1 and len(plan.slots["fbl"][0]) == 2
    bad = _cfg(tmp_path, '[sweep]\nmode = "grid"\n[sweep.grid]\n"plant.k_stop" = [0.0, -1.0]\n', "bad")
    with pytest.raises(config.ConfigError, match=r"plant\.k_stop"):
        plan_sweep(cli.read_config(bad))


def test_schema_types_come_from_annotations():
    from avss_jax.controllers.fbl import FBLConfig
    from avss_jax.sim.simulator import Simulator

    keys = schema.keys_of(Simulator)
    assert "max_steps" not in keys  # metadata config=False: not user input
    assert keys["n_sub"].kind is int and keys["travel_limit"].kind is float
    fbl = schema.keys_of(FBLConfig)
    assert fbl["poles"].kind == "poles" and fbl["u_max"].default is None  # from plant.u_max
    assert schema.keys_of(PlantParams)["ms"] == schema.Key("ms", float, 290.0)
