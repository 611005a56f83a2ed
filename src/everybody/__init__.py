"""everybody: unbiased human mesh recovery (OMR, SMPLify, EFT with a six-part shape loss).

Submodules are imported lazily so that ``import everybody`` stays cheap::

    import everybody as eb
    model = eb.body.load("anny")

Importing the package applies the thread policy of ``everybody.threads`` (passive OpenMP
waiting, as many threads as CPUs available to the process); import it before torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from everybody.threads import apply_defaults as _apply_thread_defaults
from everybody.threads import available_cpus, configure_threads

_apply_thread_defaults()  # first: before anything imports torch

__version__ = "0.1.0"

_SUBMODULES = {"body", "camera", "rotations", "render", "data", "metrics", "losses", "priors", "fit", "regressor", "viz"}


__all__ = ["available_cpus", "configure_threads"]  # submodules load lazily: eb.body, eb.fit, ...


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"everybody.{name}")
    raise AttributeError(f"module 'everybody' has no attribute {name!r}")
