"""The tuner's scenario sets: the `V x a x ms` grid (`make_scenarios`) and its jittered ensemble
(`jitter`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..model.params import PlantParams
from ..model.roads import Bump

# -- scenarios -------------------------------------------------------------------------------------


def _stack(xs):
    return jax.tree.map(lambda *a: jnp.stack(a), *xs)


def make_scenarios(plant: PlantParams, road: Bump, V=None, a=None, ms=None):
    """The grid `V x a x ms` (each a list; `None` keeps the base value) as batched `(plants,
    roads)` PyTrees, plus the list of `{"V", "a", "ms"}` rows. The controller's design model is
    *not* moved with `ms`: a car does not know its load."""
    Vs = [float(road.V)] if V is None else [float(v) for v in V]
    As = [float(road.a)] if a is None else [float(v) for v in a]
    Ms = [float(plant.ms)] if ms is None else [float(v) for v in ms]
    rows = [{"V": v, "a": h, "ms": m} for v in Vs for h in As for m in Ms]
    plants = [dataclasses.replace(plant, ms=jnp.asarray(r["ms"])) for r in rows]
    roads = [dataclasses.replace(road, V=jnp.asarray(r["V"]), a=jnp.asarray(r["a"])) for r in rows]
    return _stack(plants), _stack(roads), rows


def jitter(plants: PlantParams, roads: Bump, n: int, t_start: float, V: float, seed: int = 0):
    """Each scenario repeated `n` times, consecutively: member 0 as given, the others with the
    bump's start moved by `U(-t_start, t_start)` s and its speed scaled by `1 + U(-V, V)`.

    The objective's ensemble: through the bump the saturated loop is chaotic, so the
    loss of one scenario is a noisy function of the poles whose local gradient can point anywhere;
    the mean over nearby bumps is smoother, and its minimiser does not hang on the last bit."""
    rep = lambda a: jnp.repeat(a, n, axis=0)  # noqa: E731
    plants, roads = jax.tree.map(rep, plants), jax.tree.map(rep, roads)
    if n == 1:
        return plants, roads
    m = roads.V.shape[0]
    kt, kv = jax.random.split(jax.random.key(seed))
    first = (jnp.arange(m) % n) == 0
    dt = jnp.where(first, 0.0, t_start * jax.random.uniform(kt, (m,), minval=-1, maxval=1))
    dv = jnp.where(first, 0.0, V * jax.random.uniform(kv, (m,), minval=-1, maxval=1))
    roads = dataclasses.replace(roads, t_start=roads.t_start + dt, V=roads.V * (1 + dv))
    return plants, roads
