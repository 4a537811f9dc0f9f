"""Controllers: one concrete, final class per file."""

from ._base import AbstractController as AbstractController
from ._base import Measurement as Measurement
from ._base import OpenLoop as OpenLoop
from .passive import Passive as Passive
