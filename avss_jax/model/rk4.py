"""The classic 4th-order Runge-Kutta method for diffrax (`Simulator.solver = "rk4_diffrax"`; the
default `"rk4"` is the same tableau written out in `simulate._advance`)."""

from __future__ import annotations

import diffrax
import numpy as np


class RK4(diffrax.AbstractERK):
    """The classic 4th-order Runge-Kutta method as a diffrax explicit RK tableau (fixed step
    only: it has no error estimate). diffrax ships none."""

    tableau = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )
    interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        return 4
