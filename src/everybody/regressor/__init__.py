"""The base regressor Phi: proxy input (keypoint heatmaps + part maps) -> Anny pose, shape and camera.

>>> from everybody import regressor
>>> reg = regressor.load_default(device="cpu")                 # eval mode, trained on the synthetic `train` split
>>> boxes = regressor.crop_boxes(bbox_xywh, margin=reg.config.box_margin)            # (B, 3) (cx, cy, size)
>>> x = regressor.encode_proxy(keypoints, labels, boxes, reg.config.crop_size, reg.config.heatmap_sigma)
>>> pred = reg(x)                    # RegressorOutput: pose6d (B,22,6), pose (B,22,3), rotmat, shape (B,6), cam (B,3)
>>> transl = regressor.cam_to_translation(pred.cam, boxes, K, reg.config.crop_size)   # (B, 3) metres

Conventions (weak camera, crops, proxy channels) are documented in ``regressor.proxy``; the network
in ``regressor.model``; training in ``regressor.train_loop`` (with ``train_config``, ``train_data``
and ``train_losses``). OMR's P-step fine-tunes per-sample weight copies of ``reg`` with
``torch.func.vmap(functional_call(...))`` in eval mode.
"""

from __future__ import annotations

from everybody.regressor.model import (
    SHIPPED,
    Regressor,
    RegressorConfig,
    default_checkpoint_path,
    load,
    load_default,
)
from everybody.regressor.output import RegressorOutput
from everybody.regressor.proxy import (
    NUM_HEATMAPS,
    NUM_MASK_CHANNELS,
    PROXY_CHANNELS,
    cam_to_translation,
    crop_boxes,
    crop_labels,
    default_intrinsics,
    encode_proxy,
    translation_to_cam,
)
from everybody.regressor.train_config import TrainConfig, TrainLossWeights
from everybody.regressor.train_loop import evaluate_regressor, export_checkpoint, train

__all__ = [
    "Regressor",
    "RegressorConfig",
    "RegressorOutput",
    "TrainConfig",
    "TrainLossWeights",
    "load",
    "load_default",
    "default_checkpoint_path",
    "SHIPPED",
    "train",
    "evaluate_regressor",
    "export_checkpoint",
    "crop_boxes",
    "crop_labels",
    "encode_proxy",
    "cam_to_translation",
    "translation_to_cam",
    "default_intrinsics",
    "NUM_HEATMAPS",
    "NUM_MASK_CHANNELS",
    "PROXY_CHANNELS",
]
