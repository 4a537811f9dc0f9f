"""The sweep plan: which leaves of the `evaluate` arguments each swept key sets.

**Exactness.** A sweep row is the same computation as `avss run CONFIG --set k=v ...` of that
scenario. `plan_sweep` builds the base scenario once with `config.build` (at the first
scenario's values) and maps each swept key to the leaves of the `evaluate` arguments it sets
through the explicit paths of `config.sweep_targets` (`build` read backwards: `plant.ms` sets
`plant.ms` and also the design model's `ms` inside an FBL controller unless `[model]` pins it;
`plant.u_max` also sets `metrics.u_max` and the controllers' `u_max` unless those are given;
`controllers.NAME.prefilter_pole` sets that controller's `prefilter.pole`). Each target must be
a float scalar leaf holding the swept value in the base scenario; inside the vmapped function
those leaves are replaced by the scenario's value. Swept ranges are validated before any work
starts by resolving the config at each grid value (at the two ends of an axis of more than
`spec.CHECK_ALL` values: a parameter's checks are intervals) or at both ends of each range, so a
non-physical value fails with one line naming the key.

The arguments are split with `eqx.partition(args, eqx.is_array)`: the arrays are the leaves
above, everything else (an MLP's activation function) is the static part of the compiled
program, and a key that changes it is not sweepable.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import numpy as np

from ...config import EVAL_ARGS, ConfigError, build, sweep_targets
from .spec import SweepSpec, parse_spec, scenario_config, spec_hash


def _eval_args(scen, name):
    return (scen.plant, scen.road, scen.controllers[name], scen.reference, scen.sim, scen.metrics)


def _partition(scen, name):
    """The `evaluate` arguments of one controller, as `(arrays, static)` (`eqx.partition`)."""
    return eqx.partition(_eval_args(scen, name), eqx.is_array)


@dataclasses.dataclass
class SweepPlan:
    """A validated sweep, ready to run.

    - `cfg`: the resolved config (with `[sweep]`); `spec`: the `SweepSpec`;
    - `controllers`: names, in config order;
    - `leaves[name]`, `treedefs[name]`: the flattened array part of the `evaluate` arguments of
      the base scenario (the first scenario) for that controller;
    - `statics[name]`: their non-array part (`eqx.partition`), fixed in the compiled program;
    - `slots[name]`: per swept key, the indices of the leaves it sets (possibly none: a
      controller's key does not touch the others);
    - `chunk_size`: scenarios per chunk (`min(spec.chunk_size, n)`);
    - `spec_hash`: identifies the sweep's results (config, scenario table, chunking, format).
    """

    cfg: dict
    spec: SweepSpec
    controllers: tuple[str, ...]
    leaves: dict[str, list]
    treedefs: dict[str, Any]
    statics: dict[str, Any]
    slots: dict[str, tuple[tuple[int, ...], ...]]
    chunk_size: int
    spec_hash: str

    @property
    def keys(self) -> tuple[str, ...]:
        return self.spec.keys

    @property
    def values(self) -> np.ndarray:
        return self.spec.values

    @property
    def n_scenarios(self) -> int:
        return self.spec.values.shape[0]

    @property
    def n_chunks(self) -> int:
        return -(-self.n_scenarios // self.chunk_size)

    def chunk(self, i: int) -> np.ndarray:
        """The scenario values of chunk `i`, shape (m, k), `m <= chunk_size`."""
        return self.spec.values[i * self.chunk_size : (i + 1) * self.chunk_size]


def _explicit_slots(cfg, spec, base, base_row, names, flat) -> dict[str, list]:
    """Per controller, per swept key, the indices of the base leaves that key sets: the explicit
    paths of `config.sweep_targets`, each checked to exist as a float scalar leaf that holds the
    swept value in the base scenario. Raises `ConfigError` for a target that does not (a derived
    value) or a key that sets nothing."""
    index = {n: {jax.tree_util.keystr(path): i for i, (path, _) in enumerate(flat[n])} for n in names}
    slots = {n: [] for n in names}
    for j, key in enumerate(spec.keys):
        where = spec.prefix(key)
        any_target = False
        for n in names:
            found = []
            for target in sweep_targets(cfg, key, n, base.controllers[n]):
                head, *rest = target.split(".")
                ks = f"[{EVAL_ARGS.index(head)}]" + "".join(f".{a}" for a in rest)
                i = index[n].get(ks)
                leaf = None if i is None else np.asarray(flat[n][i][1])
                if leaf is None or leaf.shape != () or leaf.dtype != np.float64:
                    raise ConfigError(f"{where}: not sweepable: {n} has no traced scalar at {target}")
                if float(leaf) != float(base_row[j]):
                    raise ConfigError(
                        f"{where}: not sweepable: it sets {n}.{target} to a derived value, not to "
                        "the swept value"
                    )
                found.append(i)
            any_target |= bool(found)
            slots[n].append(tuple(found))
        if not any_target:
            raise ConfigError(f"{where}: has no effect on any controller's scenario")
    return slots


def plan_sweep(cfg: dict, chunk_size: int | None = None) -> SweepPlan:
    """Parse and validate the sweep of a resolved config and find what each key sets.

    **Arguments:**

    - `cfg`: a resolved config with a `[sweep]` section (`load_config`'s `cfg`).
    - `chunk_size`: scenarios per chunk (default `sweep.chunk_size`).

    **Returns:** the `SweepPlan`: the scenarios' values (`plan.chunk(i)`), the controllers and
    what each swept key sets in them; run it with `ChunkRunner(plan)`.

    Raises `ConfigError` (one line, naming the key) for a bad spec, a non-physical swept value,
    or a key that is not traced. See the module docstring.
    """
    spec = parse_spec(cfg, chunk_size)
    for j, key in enumerate(spec.keys):  # each key alone, so that the message names it
        for v in spec.bounds[j]:  # see `SweepSpec.bounds`
            try:
                scenario_config(cfg, [key], [v])
            except ConfigError as e:
                raise ConfigError(f"{spec.prefix(key)}: value {v!r} is invalid: {e}") from None
    base_row = spec.values[0]
    try:
        base_cfg = scenario_config(cfg, spec.keys, base_row)
    except ConfigError as e:
        raise ConfigError(f"sweep: the first scenario is invalid: {e}") from None
    base = build(base_cfg)
    names = tuple(base.controllers)
    parts = {n: _partition(base, n) for n in names}
    flat = {n: jax.tree_util.tree_flatten_with_path(parts[n][0]) for n in names}
    leaves = {n: [leaf for _, leaf in flat[n][0]] for n in names}
    treedefs = {n: flat[n][1] for n in names}
    statics = {n: parts[n][1] for n in names}
    slots = _explicit_slots(base_cfg, spec, base, base_row, names, {n: flat[n][0] for n in names})
    for n in names:
        seen = {}
        for key, idx in zip(spec.keys, slots[n]):
            for i in idx:
                if i in seen:
                    path = jax.tree_util.keystr(flat[n][0][i][0])
                    raise ConfigError(
                        f"{spec.prefix(key)}: sets {n}{path}, which {seen[i]} also sets; "
                        "sweep only one of them"
                    )
                seen[i] = key
    cs = min(spec.chunk_size, spec.values.shape[0])
    return SweepPlan(
        cfg=cfg,
        spec=spec,
        controllers=names,
        leaves=leaves,
        treedefs=treedefs,
        statics=statics,
        slots={n: tuple(s) for n, s in slots.items()},
        chunk_size=cs,
        spec_hash=spec_hash(cfg, spec, cs),
    )
