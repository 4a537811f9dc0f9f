"""avss_jax: the servo-hydraulic quarter-car active suspension of Pedro & Dahunsi (2011) in JAX."""

from . import _entry, _runtime

if _runtime.is_cli():  # the `avss` command: signals end it cleanly, from here on (avss_jax/_entry.py)
    _entry.install()
_runtime.configure_isa()  # reproducible CPU arithmetic, before JAX starts (avss_jax/_runtime.py)
_runtime.configure_loops()  # a closed loop's samples in one compiled function, not ~25 launches
if _runtime.is_cli():  # the `avss` command: every core as a host device, before JAX starts
    _runtime.configure_devices()

import jax as _jax  # noqa: E402

# MODEL-NOTES 10: the states span ~16 orders of magnitude; float32 loses millimetres of travel.
_jax.config.update("jax_enable_x64", True)

from . import plant as plant  # noqa: E402
from .batch_loop import batch_metrics as batch_metrics  # noqa: E402
from .batch_loop import loop_metrics as loop_metrics  # noqa: E402
from .controllers import AbstractController as AbstractController  # noqa: E402
from .controllers import Measurement as Measurement  # noqa: E402
from .controllers import OpenLoop as OpenLoop  # noqa: E402
from .controllers.fbl import FBL as FBL  # noqa: E402
from .controllers.fbl import lie_derivatives as lie_derivatives  # noqa: E402
from .controllers.pid import PID as PID  # noqa: E402
from .controllers.relay import Relay as Relay  # noqa: E402
from .experiment import evaluate as evaluate  # noqa: E402
from .experiment import evaluate_jit as evaluate_jit  # noqa: E402
from .metrics import MetricSettings as MetricSettings  # noqa: E402
from .metrics import compute_metrics as compute_metrics  # noqa: E402
from .params import PlantParams as PlantParams  # noqa: E402
from .reference import Prefilter as Prefilter  # noqa: E402
from .reference import StepSequence as StepSequence  # noqa: E402
from .roads import ISO8608 as ISO8608  # noqa: E402
from .roads import Bump as Bump  # noqa: E402
from .roads import Flat as Flat  # noqa: E402
from .roads import Sine as Sine  # noqa: E402
from .roads import Step as Step  # noqa: E402
from .simulate import Simulator as Simulator  # noqa: E402
from .simulate import Solution as Solution  # noqa: E402
from .simulate import Status as Status  # noqa: E402
from .simulate import simulate as simulate  # noqa: E402
from .simulate import simulate_jit as simulate_jit  # noqa: E402
