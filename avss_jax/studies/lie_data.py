"""The Lie networks' training data: the states that the exact FBL and the Table 2 PID visit under
eq (5) bumps (`closed_loop_states`) and the closed-form Lie derivatives there (`lie_targets`,
`avss_jax.controllers.fbl.lie_derivatives`), which `avss_jax.nn.nn_lie.fit_lie_networks` fits.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..controllers.fbl import FBL, lie_derivatives
from ..controllers.pid import PID
from ..model.params import PlantParams
from ..model.poles import to_arrays
from ..model.reference import Prefilter
from ..model.roads import Bump
from ..sim.simulate import simulate


def lie_targets(
    X: Float[ArrayLike, "M 6"], model: PlantParams
) -> tuple[Float[Array, "M 5"], Float[Array, " M"]]:
    """The closed-form Lie derivatives `[h .. Lf^4 h]` and `Lg Lf^3 h` of `model` at the states
    `X` (`avss_jax.controllers.fbl.lie_derivatives`)."""
    return jax.jit(jax.vmap(lambda x: lie_derivatives(x, model)))(jnp.asarray(X, dtype=float))


def closed_loop_states(scenario, V: ArrayLike, a: ArrayLike, poles, prefilter_pole: float) -> np.ndarray:
    """States visited by the exact FBL (`poles`, `prefilter_pole`) and the Table 2 PID under eq (5)
    bumps of speeds `V` and heights `a` (paired), on `scenario`'s plant, reference and horizon.

    **Returns:** `(len(V), 2 n_steps, 6)`: per bump, the FBL's then the PID's samples (only the
    samples before a failure).
    """

    re, im = to_arrays(poles)
    u_max = float(scenario.plant.u_max)
    fbl = FBL(
        model=scenario.model, poles_re=re, poles_im=im, prefilter=Prefilter(prefilter_pole), u_max=u_max
    )
    pid = PID(Kp=3.0, Ti=0.0133, Td=3.8404e-3, alpha=0.047, direction=-1.0, u_max=u_max)

    def run(ctrl, V, a):
        base = scenario.road if isinstance(scenario.road, Bump) else Bump()
        road = eqx.tree_at(lambda r: (r.V, r.a), base, (V, a))
        sol = simulate(scenario.plant, road, ctrl, scenario.reference, scenario.sim)
        ok = jnp.arange(sol.t.shape[0]) < sol.k_fail
        return jnp.where(ok[:, None], sol.x, sol.x[0])

    batch = eqx.filter_jit(eqx.filter_vmap(run, in_axes=(None, 0, 0)))
    V, a = jnp.asarray(V, dtype=float), jnp.asarray(a, dtype=float)
    return np.concatenate([np.asarray(batch(fbl, V, a)), np.asarray(batch(pid, V, a))], axis=1)
