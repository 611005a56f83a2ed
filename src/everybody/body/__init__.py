"""Body models behind one interface: Anny (default, embedded) and SMPL (user files).

>>> import everybody as eb
>>> model = eb.body.load("anny")                      # full mesh
>>> coarse = eb.body.load("anny", topology="notoes_collapse10pc")
>>> smpl = eb.body.load("smpl", model_path="SMPL_NEUTRAL.pkl")
"""

from __future__ import annotations

from typing import Any

from everybody.body.base import BodyModel, BodyOutput
from everybody.body.parts import NUM_PARTS, PART_NAMES

# The adapters are imported on use: ``anny`` pulls roma and with it ``torch._dynamo`` (1.3 s), which
# the keypoint tables and the dataset readers (``everybody.body.keypoints``, ``everybody.data``) and
# the photo detector do not need.

__all__ = ["BodyModel", "BodyOutput", "PART_NAMES", "NUM_PARTS", "load", "load_for_id"]


def load(name: str = "anny", **kwargs: Any) -> BodyModel:
    """Load a body model by name: "anny" (kwargs: topology, local_changes, dtype, device)
    or "smpl" (kwargs: model_path, gender)."""
    if name == "anny":
        from everybody.body.anny import load_anny

        return load_anny(**kwargs)
    if name == "smpl":
        from everybody.body.smpl import load_smpl

        return load_smpl(**kwargs)
    raise ValueError(f"unknown body model {name!r}: expected 'anny' or 'smpl'")


def load_for_id(model_id: str, **kwargs: Any) -> BodyModel:
    """Load the model named by a ``body_model`` id string, e.g. "anny-0.6.2/anny"."""
    family, _, topology = model_id.partition("/")
    if family.startswith("anny"):
        return load("anny", topology=topology or "anny", **kwargs)
    if family.startswith("smpl"):  # "smpl/<gender>": kwargs need model_path (the user's file or folder)
        return load("smpl", **{"gender": topology or "neutral", **kwargs})
    raise ValueError(f"body_model {model_id!r}: unknown model family")
