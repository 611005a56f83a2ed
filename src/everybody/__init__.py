"""everybody: unbiased human mesh recovery (OMR, SMPLify, EFT with a six-part shape loss).

Submodules are imported lazily so that ``import everybody`` stays cheap::

    import everybody as eb
    model = eb.body.load("anny")
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_SUBMODULES = {"body", "camera", "render", "data", "metrics", "losses", "priors", "fit", "regressor", "viz"}


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"everybody.{name}")
    raise AttributeError(f"module 'everybody' has no attribute {name!r}")
