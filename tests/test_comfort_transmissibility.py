"""The autodiff transmissibility of the sampled loop against small-amplitude sine runs
of the nonlinear (smooth) plant, within 5 %; and the skyhook FBL damps the bounce."""

import numpy as np
import pytest

from avss_jax.config import build, resolve
from avss_jax.sim.transmissibility import OUTPUTS, sine_response, transmissibility

POLES = [-60.0, -60.0, -69.0, -69.0]
SMOOTH = {"eps_v": 1e-3, "eps_x6": 1e-6, "eps_p": 1e3}  # PlantParams.smoothed()


def _scen(controllers):
    return build(resolve({"plant": SMOOTH, "controllers": controllers}))


@pytest.mark.parametrize(
    "ctrl, freqs",
    [
        ({"name": "passive", "kind": "passive"}, [0.5, 1.5, 3.8, 8.0, 15.0, 30.0]),
        ({"name": "sky", "kind": "fbl_sky", "poles": POLES}, [1.0, 3.8, 7.0, 15.0]),
    ],
)
def test_linear_transmissibility_matches_sine_runs(ctrl, freqs):
    scen = _scen([ctrl])
    c = scen.controllers[ctrl["name"]]
    H = transmissibility(scen.plant, c, freqs)
    for i, f in enumerate(freqs):
        r = sine_response(scen.plant, c, f, 1e-7)  # strut velocities << eps_v = 1 mm/s
        assert r["status"] == 0
        for k in OUTPUTS:
            assert abs(abs(r[k]) / abs(H[k][i]) - 1) < 0.05, (f, k, abs(r[k]), abs(H[k][i]))


def test_skyhook_damps_the_bounce():
    """FBL of travel: the bounce pair on |z| ~ 1 (undamped zero dynamics); FBL of travel minus
    sky x v_cm at the default sky: damped, as the fbl_sky docstring's zeta = 0.3 predicts."""
    scen = _scen(
        [{"name": "fbl", "kind": "fbl", "poles": POLES}, {"name": "sky", "kind": "fbl_sky", "poles": POLES}]
    )
    Ts = 1e-3
    zeta = {}
    for name, c in scen.controllers.items():
        z = transmissibility(scen.plant, c, [1.0])["eig_z"]
        s = np.log(z[np.abs(z - 1) > 1e-9]) / Ts  # drop the controller's pass-through constants
        bounce = s[(np.abs(s.imag) > 15) & (np.abs(s.imag) < 35)]  # near 24 rad/s (3.8 Hz)
        zeta[name] = float(np.min(-bounce.real / np.abs(bounce)))
    assert abs(zeta["fbl"]) < 0.005
    assert 0.2 < zeta["sky"] < 0.4, zeta
