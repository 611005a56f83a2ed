"""Camera and placement of the synthetic world (pinhole, OpenCV frame, camera at the origin).

Standard camera: focal length f ~ U(``focal_range``) x ``image_size`` / 256 (fx = fy,
principal point at the image centre). The body is placed (depth and lateral offset, a few
fixed-point iterations on the exact projection) so that its tight projected box, grown by a
detector-like margin m ~ U(``box_margin_range``), spans a fraction U(``fill_range``) of the
image along its longer side, at a random position inside the image (``place_standard``).

Wide camera (``WideConfig``): f log-uniform in ``focal_range``; a framing (``FRAMINGS``) picks
the vertices that are placed (``framing_sets``; the others may leave the image), with a
placement robust to strong perspective (``place_wide``), and every vertex at least
``min_depth_m`` in front of the camera.

The uniforms per item are fixed: ``NUM_CAMERA_UNIFORMS`` (focal, margin, fill, offset x/y) and
``NUM_WIDE_CAMERA_UNIFORMS`` (the same and the framing).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from everybody.synth.config import FRAMINGS, SynthConfig, WideConfig
from everybody.synth.pose_geometry import dominant_bone_names

__all__ = [
    "NUM_CAMERA_UNIFORMS",
    "NUM_WIDE_CAMERA_UNIFORMS",
    "standard_camera",
    "wide_camera",
    "intrinsics",
    "framing_sets",
    "place_standard",
    "place_wide",
]

NUM_CAMERA_UNIFORMS = 5
NUM_WIDE_CAMERA_UNIFORMS = 6  # focal, margin, fill, offset x/y, framing


def standard_camera(u: Tensor, config: SynthConfig, vertices: Tensor) -> tuple[Tensor, Tensor]:
    """(B, NUM_CAMERA_UNIFORMS) uniforms and root-centred camera-frame vertices (B, N, 3) ->
    focal length f (B,) in pixels and translation (B, 3) in metres."""
    cfg = config
    S = cfg.image_size
    f = (cfg.focal_range[0] + (cfg.focal_range[1] - cfg.focal_range[0]) * u[:, 0]) * (S / 256.0)
    margin = cfg.box_margin_range[0] + (cfg.box_margin_range[1] - cfg.box_margin_range[0]) * u[:, 1]
    fill = cfg.fill_range[0] + (cfg.fill_range[1] - cfg.fill_range[0]) * u[:, 2]
    return f, place_standard(vertices, f, S, margin, fill, 2 * u[:, 3:5] - 1)


def wide_camera(
    u: Tensor, config: WideConfig, size: int, vertices: Tensor, framed: Tensor, anchor: int
) -> tuple[Tensor, Tensor, Tensor]:
    """(B, NUM_WIDE_CAMERA_UNIFORMS) uniforms, vertices (B, N, 3) and ``framing_sets`` (framed,
    anchor) -> focal length f (B,) in pixels, translation (B, 3) in metres and the framing (B,)
    long (``FRAMINGS`` index)."""
    w, S = config, size
    lf0, lf1 = math.log(w.focal_range[0]), math.log(w.focal_range[1])
    f = torch.exp(lf0 + (lf1 - lf0) * u[:, 0]) * (S / 256.0)
    margin = w.box_margin_range[0] + (w.box_margin_range[1] - w.box_margin_range[0]) * u[:, 1]
    fill = w.fill_range[0] + (w.fill_range[1] - w.fill_range[0]) * u[:, 2]
    fw = torch.tensor(w.framing_probs, dtype=torch.float64)
    cdf = (fw.cumsum(0) / fw.sum()).to(u.dtype)
    framing = torch.searchsorted(cdf, u[:, 5].contiguous(), right=True).clamp_max(len(FRAMINGS) - 1)
    # place the framed vertices (the others replaced by an always-framed anchor vertex)
    keep = framed[framing]  # (B, N)
    framed_v = torch.where(keep[..., None], vertices, vertices[:, anchor : anchor + 1])
    transl = place_wide(framed_v, f, S, margin, fill, 2 * u[:, 3:5] - 1, w.min_depth_m)
    # no vertex behind (or grazing) the camera: move the body away where needed
    near = (vertices[..., 2] + transl[:, None, 2]).amin(1)
    transl[:, 2] = transl[:, 2] + (w.min_depth_m - near).clamp_min(0)
    return f, transl, framing


def intrinsics(f: Tensor, size: int) -> Tensor:
    """(B, 3, 3) K of focal lengths f (B,) with the principal point at the centre of a square image."""
    B = f.shape[0]
    K = torch.zeros(B, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, size / 2.0, size / 2.0, 1.0
    return K


def place_standard(
    vertices: Tensor, f: Tensor, size: int, margin: Tensor, fill: Tensor, offset: Tensor
) -> Tensor:
    """Translation (B, 3) placing root-centred camera-frame vertices (B, N, 3) in a size x size
    image with focal f (B,) and principal point at the centre (see the module docstring).

    Fixed-point iterations on every 8th vertex set the depth (box size) and the lateral offset
    (box position); a final pass on all vertices moves the body away until the grown box fits.
    """
    c = size / 2.0
    target = fill * size / margin  # tight box's longer side, pixels
    sub = vertices[:, ::8]
    ext = (sub[..., :2].amax(1) - sub[..., :2].amin(1)).amax(-1)
    tz = f * ext / target + (-sub[..., 2].amin(1)).clamp_min(0)
    t = torch.stack([torch.zeros_like(tz), torch.zeros_like(tz), tz], -1)

    for _ in range(4):
        lo, hi = image_box(sub, t, f, c)
        wh = hi - lo
        t[:, 2] = t[:, 2] * wh.amax(-1) / target
        lo, hi = image_box(sub, t, f, c)
        wh = hi - lo
        slack = ((size - margin[:, None] * wh) / 2).clamp_min(0)
        t[:, :2] = t[:, :2] + (c + offset * slack - (lo + hi) / 2) * t[:, 2:3] / f[:, None]
    # safety on the full mesh: the grown box must lie inside the image
    return move_inside(vertices, t, f, size, margin, torch.zeros_like(tz), growth=1.02, rounds=20)


def image_box(v: Tensor, t: Tensor, f: Tensor, c: float) -> tuple[Tensor, Tensor]:
    """Pixel box (lo, hi) (B, 2) of vertices (B, N, 3) moved by t (B, 3), focal f (B,), centre c."""
    P = v + t[:, None]
    uv = f[:, None, None] * P[..., :2] / P[..., 2:].clamp_min(1e-3) + c
    return uv.amin(1), uv.amax(1)


def move_inside(
    vertices: Tensor,
    t: Tensor,
    f: Tensor,
    size: int,
    margin: Tensor,
    zref: Tensor,
    growth: float,
    rounds: int,
) -> Tensor:
    """Move the bodies whose grown box (``margin`` x the vertices' box) leaves the image away from
    the camera (their distance zref + t_z times ``growth`` per round) and towards the image centre,
    for up to ``rounds`` rounds; zref (B,): the depth of the reference point that t_z offsets."""
    c = size / 2.0
    for _ in range(rounds):
        lo, hi = image_box(vertices, t, f, c)
        centre, half = (lo + hi) / 2, margin[:, None] * (hi - lo) / 2
        out = ((centre - half < -0.5) | (centre + half > size + 0.5)).any(-1)
        if not bool(out.any()):
            break
        t[:, 2] = torch.where(out, (t[:, 2] + zref) * growth - zref, t[:, 2])
        shift = (c - centre) * 0.1 * out[:, None]
        t[:, :2] = t[:, :2] + shift * (t[:, 2:3] + zref[:, None]) / f[:, None]
    return t


def place_wide(
    vertices: Tensor, f: Tensor, size: int, margin: Tensor, fill: Tensor, offset: Tensor, min_depth: float
) -> Tensor:
    """``place_standard`` for the wide camera, robust to strong perspective: the framed vertices (B, N, 3)
    may span more depth than their distance to the camera (close-ups, pitched bodies).

    The fixed-point step scales the distance of the vertices' mean depth (not the root's) by the
    box ratio, damped to [0.5, 2] per step, and never brings a framed vertex nearer than
    ``min_depth`` metres; the lateral step uses that mean depth too. The final pass on all the
    framed vertices moves the body away until the grown box fits, as in ``place_standard``.
    """
    c = size / 2.0
    target = fill * size / margin
    sub = vertices[:, ::8]
    zbar = sub[..., 2].mean(1)
    floor = min_depth - sub[..., 2].amin(1)  # smallest root depth keeping every framed vertex in front
    ext = (sub[..., :2].amax(1) - sub[..., :2].amin(1)).amax(-1)
    tz = torch.maximum(f * ext / target - zbar, floor)
    t = torch.stack([torch.zeros_like(tz), torch.zeros_like(tz), tz], -1)

    for _ in range(8):
        lo, hi = image_box(sub, t, f, c)
        ratio = ((hi - lo).amax(-1) / target).clamp(0.5, 2.0)
        t[:, 2] = torch.maximum((t[:, 2] + zbar) * ratio - zbar, floor)
        lo, hi = image_box(sub, t, f, c)
        wh = hi - lo
        slack = ((size - margin[:, None] * wh) / 2).clamp_min(0)
        t[:, :2] = t[:, :2] + (c + offset * slack - (lo + hi) / 2) * (t[:, 2:3] + zbar[:, None]) / f[:, None]
    # safety on all the framed vertices: the grown box must lie inside the image
    return move_inside(vertices, t, f, size, margin, zbar, growth=1.03, rounds=40)


def framing_sets(model: torch.nn.Module) -> tuple[Tensor, int]:
    """Vertices the wide camera frames, per ``FRAMINGS`` entry: (len(FRAMINGS), N) bool, and the
    index of an always-framed anchor vertex (a head vertex).

    By each vertex's dominant bone: "full" every vertex; "knees" all but the shins, feet and
    toes (the frame ends near the knees); "waist" the head part plus spine01..spine03,
    clavicles, shoulders and upper arms (the frame ends near the waist; hands may fall outside).
    """
    names = dominant_bone_names(model.raw)
    parts = model.vertex_parts
    lower = torch.tensor([any(k in nm for k in ("lowerleg", "foot", "toe")) for nm in names])
    upper = torch.tensor(
        [
            nm in ("spine01", "spine02", "spine03") or nm.startswith(("clavicle", "shoulder", "upperarm"))
            for nm in names
        ]
    )
    full = torch.ones(len(names), dtype=torch.bool)
    waist = upper | (parts == 0)
    anchor = int(torch.nonzero(parts == 0)[0, 0])  # any head vertex: framed in every framing
    return torch.stack([full, ~lower, waist]), anchor
