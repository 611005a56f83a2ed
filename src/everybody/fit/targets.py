"""``build_targets``: a loaded batch (``everybody.data.load_batch``) -> the fit's ``Targets``.

Keypoints, K and boxes are rescaled per item to fitting pixels (``FIT_BOX_PX``); masks are cropped
to the square mask crop where L_shape is rendered (``losses.part_targets``), with the crop pixels
outside the image marked unknown; the network's input is its proxy maps or, for an RGB network,
its own image crop.
"""

from __future__ import annotations

import torch

from everybody import regressor as reg
from everybody.body.parts import UNKNOWN
from everybody.camera import crop_intrinsics
from everybody.fit.objective import Targets
from everybody.losses import part_targets
from everybody.regressor.proxy import crop_pixel_centres
from everybody.regressor.spin_adapter import needs_rgb

FIT_BOX_PX = 320.0  # crop boxes larger than this are fitted in pixels scaled down to it (Targets)


def _crop_each(labels, boxes: torch.Tensor, size: int, fill: int) -> torch.Tensor:
    """Label maps -> (B, size, size) uint8 crops; ``labels`` is a (B, H, W) tensor or a list of
    (H_i, W_i) tensors (images of different sizes), cropped one by one."""
    if isinstance(labels, torch.Tensor):
        return reg.crop_labels(labels, boxes, size, fill=fill)
    return torch.cat([reg.crop_labels(lab[None], boxes[b : b + 1], size, fill=fill) for b, lab in enumerate(labels)])


def _inside_image(boxes: torch.Tensor, size: torch.Tensor, crop: int) -> torch.Tensor | None:
    """(B, 1, crop, crop) 1.0 where a crop pixel's centre is inside its image, or None if all are."""
    xs, ys = crop_pixel_centres(boxes.float(), crop)  # (B, S) image coordinates
    W, H = size[:, 0:1].float(), size[:, 1:2].float()
    okx, oky = (xs >= 0) & (xs < W), (ys >= 0) & (ys < H)
    inside = oky[:, :, None] & okx[:, None, :]
    return None if bool(inside.all()) else inside[:, None].float()


def build_targets(batch: dict, regressor: torch.nn.Module, mask_crop: int, device: str) -> Targets:
    """Targets from a ``everybody.data.load_batch`` dict (labels masks; ragged lists allowed).

    ``Targets.proxy`` is the network's input: the keypoint / part maps of ``regressor.proxy``, or
    for an RGB network (``spin_adapter.needs_rgb``) its image crop (the batch needs ``image``).

    A batch may mix images of any size, and part masks with silhouettes. Keypoints, K and boxes
    are rescaled per item to fitting pixels (``Targets.pixel_scale``; 1 unless the crop box
    exceeds ``FIT_BOX_PX``).
    """
    kp = batch["keypoints"].float()
    w = (kp[..., 2] > 0).float()
    boxes_img = reg.crop_boxes(batch["bbox"].float(), margin=regressor.config.box_margin)
    K = batch["K"].float()
    if not bool(batch["has_K"].all()):
        default = reg.default_intrinsics(batch["size"][:, 0], batch["size"][:, 1])
        K = torch.where(batch["has_K"][:, None, None], K, default)
    scale = (FIT_BOX_PX / boxes_img[:, 2]).clamp(max=1.0)  # (B,) fitting px per image px
    kp_fit = torch.cat([kp[..., :2] * scale[:, None, None], w[..., None]], -1)
    boxes = boxes_img * torch.stack([scale, scale, scale], -1)
    K_fit = K.clone()
    K_fit[:, :2] = K[:, :2] * scale[:, None, None]
    labels = batch.get("mask")
    kind = batch.get("mask_kind")
    crop_size = regressor.config.crop_size
    if needs_rgb(regressor):  # an RGB network (SPIN): its own crop of the image
        if batch.get("image") is None:
            raise ValueError("the base network takes RGB crops: the batch has no images (load_batch(images=True))")
        proxy = regressor.encode_input(batch["image"], boxes_img)
    elif labels is None:
        proxy = reg.encode_proxy(kp, None, boxes_img, crop_size=crop_size, sigma=regressor.config.heatmap_sigma)
    else:
        proxy_labels = _crop_each(labels, boxes_img, crop_size, UNKNOWN)
        proxy = reg.encode_proxy(kp, proxy_labels, boxes_img, crop_size=crop_size,
                                 sigma=regressor.config.heatmap_sigma, labels_cropped=True)  # fmt: skip
    masks = present = has_mask = sil_items = fg_all = valid = None
    K_crop = None
    if labels is not None:
        crop = _crop_each(labels, boxes_img, mask_crop, 0).long()
        has_mask = kind > 0
        sil = kind == 2
        parts, fg, present = part_targets(crop)
        if bool(sil.all()) and bool(has_mask.any()):
            masks = fg
        else:
            masks = parts
            if bool(sil.any()):
                sil_items, fg_all = sil, fg
        K_crop = crop_intrinsics(K_fit, boxes, mask_crop)
        valid = _inside_image(boxes_img, batch["size"], mask_crop)
    seen = kp[..., 2] > 0
    hips_unseen = ~(seen[:, 11] | seen[:, 12])
    legs_unseen = ~seen[:, 13:17].any(-1)
    t = Targets(keypoints=kp_fit, K=K_fit, boxes=boxes, proxy=proxy, K_crop=K_crop, masks=masks, present=present,
                has_mask=has_mask, silhouette=sil_items, fg=fg_all, pixel_scale=scale, valid=valid,
                hips_unseen=hips_unseen if bool(hips_unseen.any()) else None,
                legs_unseen=legs_unseen if bool(legs_unseen.any()) else None)  # fmt: skip
    return t.to(device)
