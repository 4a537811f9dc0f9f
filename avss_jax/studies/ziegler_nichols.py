"""Ziegler-Nichols tuning of the eq (18) PID on the simulated plant (Section 3.1, decay ratio 0.25).

The ultimate gain and period are found by the relay experiment (Astrom & Hagglund 1984), the
standard safe way to run Ziegler-Nichols' closed-loop test: a relay of amplitude `d` drives the
loop into its limit cycle at the phase-crossover frequency, so `Pu` is the cycle's period and
`Ku = 4 d / (pi a)` with `a` the travel amplitude. The classic quarter-decay rule then gives
`Kp = 0.6 Ku`, `Ti = Pu / 2`, `Td = Pu / 8`. The derivative filter `alpha` is not part of the rule;
Table 2's 0.047 is kept by default.

On the Table 1 plant (u in metres of spool, `Kv = 1`) this finds Ku = 1.28, Pu = 0.053 s, so
Kp = 0.77, Ti = 0.027 s, Td = 6.6e-3 s: the same scale as Table 2 (3.0, 0.0133, 3.84e-3), which
supports reading the paper's u on the same scale as ours.
"""

from __future__ import annotations

import numpy as np

from ..controllers.relay import Relay
from ..model.params import PlantParams
from ..model.reference import StepSequence
from ..model.roads import Flat
from ..sim.simulate import simulate_jit
from ..sim.simulator import Simulator


def relay_experiment(
    plant: PlantParams, d: float = 1e-4, t_final: float = 2.0, Ts: float = 1e-3
) -> tuple[float, float]:
    """Ultimate gain `Ku` and period `Pu` (s) from a relay limit cycle on the simulated plant.

    The first half of the run is discarded as transient. Raises `ValueError` if no limit cycle
    forms (fewer than 4 upward zero crossings).
    """
    sol = simulate_jit(
        plant,
        Flat(),
        Relay(d=d),
        StepSequence(times=(0.0,), levels=(0.0,)),
        Simulator(t_final=t_final, Ts=Ts),
    )
    half = len(sol.t) // 2
    y = np.asarray(sol.y)[half:]
    t = np.asarray(sol.t)[half:]
    yc = y - y.mean()
    up = t[1:][(yc[:-1] < 0) & (yc[1:] >= 0)]
    if int(sol.status) != 0 or len(up) < 4:
        raise ValueError("relay experiment: no limit cycle formed; change d or t_final")
    Pu = float(np.median(np.diff(up)))
    a = float((y.max() - y.min()) / 2)
    return 4 * d / (np.pi * a), Pu


def zn_gains(Ku: float, Pu: float, alpha: float = 0.047) -> dict[str, float]:
    """Classic Ziegler-Nichols PID gains (quarter-amplitude decay) for eq (18)."""
    return {"Kp": 0.6 * Ku, "Ti": 0.5 * Pu, "Td": 0.125 * Pu, "alpha": alpha}
