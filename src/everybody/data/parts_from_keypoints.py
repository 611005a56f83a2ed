"""Six-part label maps (LSP convention, FORMAT.md) from a person silhouette and COCO-17 keypoints.

No human-parsing model is available offline, so the part masks of photos are derived geometrically
from the segmenter's silhouette and the 2D keypoints:

1. the body's 2D skeleton is built from the known keypoints: a torso polygon (shoulders and hips,
   shoulders pulled in, raised, hips pushed apart), a neck and head capsule (mid-shoulder towards
   the face centre and past it), upper and lower arm segments extended past the wrist for the
   hand, upper and lower leg segments extended past the ankle for the foot;
2. each limb and head segment gets a radius: the silhouette's half-width along it (distance
   transform), clipped to an anatomical prior range relative to the body scale T (the torso length);
   the torso gets a thickness outside its polygon the same way (side views);
3. every silhouette pixel gets the part of smallest cost, cost = signed distance to the part's
   shape (distance to the segment minus its radius, or the signed distance to the torso polygon
   minus its thickness). A visible limb (v = 2) gets a bonus inside its capsule so that it is drawn
   over the torso and the other limbs (an arm in front of the belly); an occluded one (v = 1) a
   penalty (an arm behind the back leaves the torso alone). The legs are cut flat at the hips
   (tilted so that the buttocks and the crotch stay torso).

The geometry lives in ``PartsConfig``; its defaults were tuned on synthetic validation seeds
(``benchmarks/bench_parts_from_keypoints.py``: mean part IoU about 0.80 on clean synthetic data).

Conventions (FORMAT.md): keypoints are (17, 3) rows (x, y, v) in COCO-17 order, pixel coordinates
with the origin at the top-left corner of the top-left pixel, so the centre of pixel (i, j) is
(j + 0.5, i + 0.5); v = 0 means unknown (the row carries no signal), 1 labelled but occluded,
2 visible (v is rounded to 0, 1, 2; non-finite rows and points more than 10 image sizes away count as
unknown). Labels: 0 background, 1 head, 2 torso, 3 left arm, 4 right arm, 5 left leg, 6 right leg,
"left" being the subject's left; hands belong to the arms, feet to the legs, the neck to the head.

Missing keypoints drop their segments: an arm needs its elbow or wrist, a leg its knee or ankle, so
a portrait cut at the waist never gets legs; with shoulders but no hips (or the reverse) the torso
polygon is extended one body scale away from the face (towards the shoulders); with neither, pixels
outside every known part are torso, and with no usable keypoint at all the whole silhouette is
torso. Left and right follow the keypoints as given: a swap cannot be detected here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["parts_from_keypoints", "PartsConfig", "PART_NAMES"]

PART_NAMES = ("background", "head", "torso", "left_arm", "right_arm", "left_leg", "right_leg")
HEAD, TORSO, LARM, RARM, LLEG, RLEG = 1, 2, 3, 4, 5, 6

NOSE, LEYE, REYE, LEAR, REAR = 0, 1, 2, 3, 4
LSH, RSH, LEL, REL, LWR, RWR = 5, 6, 7, 8, 9, 10
LHIP, RHIP, LKN, RKN, LANK, RANK = 11, 12, 13, 14, 15, 16


@dataclass(frozen=True)
class PartsConfig:
    """Tunable geometry of ``parts_from_keypoints``.

    The defaults were tuned (coordinate descent on the mean part IoU) on the synthetic validation
    seeds only: ``synth --split standard --seed 204`` and ``--split obese --seed 205``, 96 clean
    images each. Lengths are in units of the body scale T (the torso length, mid-shoulder to
    mid-hip, or a proxy for it) unless noted. Limb and head radii are the silhouette's half-width
    measured along the segment (its distance transform), clipped to a prior range ``(lo, hi)`` x T and
    multiplied by ``k_*``.
    """

    hand_ext: float = 0.56  # hand: segment past the wrist, fraction of the forearm's length
    foot_ext: float = 0.1  # foot: segment past the ankle, fraction of the lower leg's length
    head_ext: float = 0.35  # head segment past the face centre, fraction of mid-shoulder -> face centre
    torso_down: float = 0.01  # torso polygon extended below the hips, fraction of the torso axis
    torso_up: float = 0.115  # torso polygon extended above the shoulders, fraction of the torso axis
    sh_in: float = 0.37  # shoulders of the polygon pulled towards each other, fraction of their distance
    hip_out: float = 0.06  # hips of the polygon pushed apart, fraction of their distance
    r_uarm: tuple[float, float] = (0.124, 0.14)  # upper arm radius range (x T)
    r_farm: tuple[float, float] = (0.124, 0.14)  # forearm and hand
    r_thigh: tuple[float, float] = (0.106, 0.154)
    r_shin: tuple[float, float] = (0.106, 0.154)  # lower leg and foot
    taper_arm: float = 1.15  # radius at the shoulder, fraction of the upper arm's (deltoid)
    taper_leg: float = 1.32  # radius at the hip, fraction of the thigh's
    r_head: tuple[float, float] = (0.12, 0.35)
    r_torso: tuple[float, float] = (0.02, 0.35)  # torso thickness outside its polygon (x T)
    layer_gap: float = 0.25  # bonus (x T) of a visible (v = 2) limb inside its capsule: drawn in front
    occ_gap: float = 0.049  # penalty (x T) of an occluded (v = 1) limb: behind the rest
    neck_up: float = 0.89  # the neck starts this far from mid-shoulder towards the face centre
    k_neck: float = 1.16  # neck radius, fraction of the head radius
    leg_cut: float = 10.5  # cost slope above the hip line across the thigh: a flat leg-torso boundary
    leg_off: float = 0.05  # that line moved down the thigh (x T)...
    leg_tilt: float = 0.3  # ... and tilted: lower by 0.3 x the distance towards the back (or midline)
    back_w: float = 2.0  # weight of the back (away from the face) against the midline in that tilt
    arm_cut: float = 0.0  # the same slope at the shoulder (off)
    k_arm: float = 0.7
    k_leg: float = 1.06
    k_head: float = 1.23
    k_torso: float = 0.98
    alpha: float = 0.035  # costs are (distance - radius) / radius ** alpha (0: plain signed distances)


@dataclass
class _Seg:
    part: int
    a: np.ndarray
    b: np.ndarray
    radius: float  # at a; linear to radius_b at b
    radius_b: float
    vis: tuple[float, float] | None  # visibility (1: v = 2, 0: v = 1) of a and b; None: neutral
    cut: float = 0.0  # cost slope for points behind the cut line through a (the limb's root)
    cut_off: float = 0.0  # the cut line is at distance cut_off + cut_tilt * (q - a).cut_w from a along a-b
    cut_tilt: float = 0.0
    cut_w: np.ndarray | None = None


def _seg_dist(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points (px, py) to the segment a-b (a point when a == b)."""
    dx, dy = float(b[0] - a[0]), float(b[1] - a[1])
    qx, qy = px - np.float32(a[0]), py - np.float32(a[1])
    L2 = dx * dx + dy * dy
    if L2 < 1e-12:
        return np.hypot(qx, qy)
    t = np.clip((qx * np.float32(dx) + qy * np.float32(dy)) * np.float32(1.0 / L2), 0.0, 1.0)
    return np.hypot(qx - t * np.float32(dx), qy - t * np.float32(dy))


def _poly_signed_dist(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance to a closed polygon (vertices (K, 2)): negative inside (even-odd rule)."""
    K = len(poly)
    d = np.full(px.shape, np.inf, np.float32)
    inside = np.zeros(px.shape, bool)
    for k in range(K):
        a, b = poly[k], poly[(k + 1) % K]
        d = np.minimum(d, _seg_dist(px, py, a, b))
        if a[1] != b[1]:
            cross = (a[1] > py) != (b[1] > py)
            xint = a[0] + (py - a[1]) * np.float32((b[0] - a[0]) / (b[1] - a[1]))
            inside ^= cross & (px < xint)
    d[inside] *= -1.0
    return d


class _Radius:
    """Half-widths of the silhouette (distance to the background) sampled along segments."""

    MAX_PIXELS = 2_000_000  # larger boxes: the distance transform of a subsampled silhouette

    def __init__(self, crop: np.ndarray, i0: int, j0: int) -> None:
        self.step = max(1, int(np.ceil(np.sqrt(crop.size / self.MAX_PIXELS))))
        sub = crop[:: self.step, :: self.step]
        dt = ndimage.distance_transform_edt(np.pad(sub, 1))[1:-1, 1:-1]
        self.dt = (dt * self.step).astype(np.float32)
        self.i0, self.j0 = i0, j0

    def along(self, a: np.ndarray, b: np.ndarray, t0: float = 0.25, t1: float = 0.75) -> float:
        """Median half-width at the silhouette points of a-b between fractions t0 and t1 (0 if none)."""
        t = np.linspace(t0, t1, 9)
        x = a[0] + t * (b[0] - a[0])
        y = a[1] + t * (b[1] - a[1])
        i = np.floor((y - self.i0) / self.step).astype(int)
        j = np.floor((x - self.j0) / self.step).astype(int)
        h, w = self.dt.shape
        inb = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        vals = self.dt[i[inb], j[inb]]
        vals = vals[vals > 0]
        return float(np.median(vals)) if len(vals) else 0.0


def _body_scale(p: np.ndarray, ok: np.ndarray, area: int) -> float:
    """A body length T in pixels: the torso length (mid-shoulder to mid-hip) or a proxy for it."""
    cands = []
    if ok[LSH] and ok[RSH] and ok[LHIP] and ok[RHIP]:
        cands.append(np.linalg.norm((p[LSH] + p[RSH]) / 2 - (p[LHIP] + p[RHIP]) / 2))
    for s, h in ((LSH, LHIP), (RSH, RHIP)):
        if ok[s] and ok[h]:
            cands.append(np.linalg.norm(p[s] - p[h]))
    if ok[LSH] and ok[RSH]:
        cands.append(1.3 * np.linalg.norm(p[LSH] - p[RSH]))
    for a, b, f in ((LHIP, LKN, 1.2), (RHIP, RKN, 1.2), (LKN, LANK, 1.2), (RKN, RANK, 1.2),
                    (LSH, LEL, 1.6), (RSH, REL, 1.6), (LEL, LWR, 1.8), (REL, RWR, 1.8)):
        if ok[a] and ok[b]:
            cands.append(f * np.linalg.norm(p[a] - p[b]))
    s = max(cands) if cands else 0.0
    return float(s) if s > 1.0 else float(max(np.sqrt(area) / 2.5, 1.0))


@dataclass
class _Torso:
    poly: np.ndarray  # (K, 2) vertices
    extra: float  # thickness of the torso outside the polygon, pixels


def _skeleton(
    p: np.ndarray, v: np.ndarray, rad: _Radius, T: float, cfg: PartsConfig
) -> tuple[list[_Seg], _Torso | None]:
    """Segments of head and limbs, and the torso polygon (or None)."""
    ok = v > 0
    segs: list[_Seg] = []

    def radius(a: np.ndarray, b: np.ndarray, rng: tuple[float, float], t0: float = 0.25,
               t1: float = 0.75) -> float:
        r = rad.along(a, b, t0, t1)
        lo, hi = rng[0] * T, rng[1] * T
        return float(np.clip(r if r > 0 else (lo + hi) / 2, lo, hi))

    # limbs: chains root -> mid -> end, extended past the end (hand, foot)
    limbs = ((LARM, (LSH, LEL, LWR), cfg.hand_ext, cfg.r_uarm, cfg.r_farm, cfg.k_arm, cfg.arm_cut, cfg.taper_arm),
             (RARM, (RSH, REL, RWR), cfg.hand_ext, cfg.r_uarm, cfg.r_farm, cfg.k_arm, cfg.arm_cut, cfg.taper_arm),
             (LLEG, (LHIP, LKN, LANK), cfg.foot_ext, cfg.r_thigh, cfg.r_shin, cfg.k_leg, cfg.leg_cut, cfg.taper_leg),
             (RLEG, (RHIP, RKN, RANK), cfg.foot_ext, cfg.r_thigh, cfg.r_shin, cfg.k_leg, cfg.leg_cut, cfg.taper_leg))
    front = _facing(p, ok)
    for part, chain, ext, rng_up, rng_lo, k, cut, taper in limbs:
        if not (ok[chain[1]] or ok[chain[2]]):
            continue  # a hip (shoulder) alone is no leg (arm): never invent limbs below a waist-cut photo
        idx = [j for j in chain if ok[j]]
        for a_k, b_k in zip(idx[:-1], idx[1:], strict=True):
            root = a_k == chain[0]
            r = k * radius(p[a_k], p[b_k], rng_up if root else rng_lo)
            seg = _Seg(part, p[a_k], p[b_k], r * (taper if root else 1.0), r,
                       (float(v[a_k] == 2), float(v[b_k] == 2)), cut if root else 0.0)
            if root and part in (LLEG, RLEG) and cut:
                other = RHIP if a_k == LHIP else LHIP
                g = (p[other] - p[a_k]) if ok[other] else np.zeros(2)
                if front is not None:
                    g = g - cfg.back_w * front
                d = p[b_k] - p[a_k]
                n = np.linalg.norm(d)
                if n > 1e-6:
                    w = np.array([-d[1], d[0]]) / n
                    proj = float(g @ w)
                    if abs(proj) > 0.05 * T:
                        seg.cut_w = w if proj > 0 else -w
                        seg.cut_tilt = cfg.leg_tilt
                seg.cut_off = cfg.leg_off * T
            segs.append(seg)
        if len(idx) >= 2 and idx[-1] == chain[2]:
            a, b = p[idx[-2]], p[idx[-1]]
            w = float(v[idx[-1]] == 2)
            r = segs[-1].radius_b
            segs.append(_Seg(part, b, b + ext * (b - a), r, r, (w, w)))
        elif len(idx) == 1:  # only the elbow / knee or the wrist / ankle: a blob
            w = float(v[idx[0]] == 2)
            r = k * radius(p[idx[0]], p[idx[0]], rng_lo, 0.5, 0.5)
            segs.append(_Seg(part, p[idx[0]], p[idx[0]], r, r, (w, w)))

    # head: neck -> face centre -> past it
    face = [j for j in (NOSE, LEYE, REYE, LEAR, REAR) if ok[j]]
    mid_sh = None
    if ok[LSH] and ok[RSH]:
        mid_sh = (p[LSH] + p[RSH]) / 2
    elif ok[LSH] or ok[RSH]:
        mid_sh = p[LSH] if ok[LSH] else p[RSH]
    if face:
        ears = [j for j in (LEAR, REAR) if ok[j]]
        centre = p[ears].mean(0) if ears else p[face].mean(0)
        r_head = cfg.k_head * radius(centre, centre, cfg.r_head, 0.5, 0.5)
        if mid_sh is not None:
            neck = mid_sh + cfg.neck_up * (centre - mid_sh)
            segs.append(_Seg(HEAD, neck, centre, cfg.k_neck * r_head, cfg.k_neck * r_head, None))
            segs.append(_Seg(HEAD, centre, centre + cfg.head_ext * (centre - mid_sh), r_head, r_head, None))
        else:
            segs.append(_Seg(HEAD, centre, centre, 1.3 * r_head, 1.3 * r_head, None))  # no neck: a disc

    # torso polygon: shoulders and hips; with only one of the two, the other end is guessed one
    # body scale away (a chest-cut portrait still has a torso, below its shoulders)
    torso = None
    top = [p[j] for j in (LSH, RSH) if ok[j]]
    bot = [p[j] for j in (RHIP, LHIP) if ok[j]]
    face_c = np.mean(p[face], 0) if face else None
    if top and not bot:
        bot = [q + _away(top, face_c, np.array([0.0, 1.0])) * T for q in reversed(top)]
    elif bot and not top:
        knees = [p[j] for j in (LKN, RKN, LANK, RANK) if ok[j]]
        below = np.mean(knees, 0) if knees else None
        top = [q - _away(bot, below, np.array([0.0, -1.0])) * T for q in reversed(bot)]
    if top and bot:
        mid_t, mid_b = np.mean(top, 0), np.mean(bot, 0)
        axis = mid_b - mid_t
        if len(top) == 2:
            top = [q + cfg.sh_in * (mid_t - q) * 2 for q in top]
        if len(bot) == 2:
            bot = [q + cfg.hip_out * (q - mid_b) * 2 for q in bot]
        top = [q - cfg.torso_up * axis for q in top]
        bot = [q + cfg.torso_down * axis for q in bot]
        poly = np.array(top + bot, np.float64)
        half = 0.25 * (np.linalg.norm(top[0] - top[-1]) + np.linalg.norm(bot[0] - bot[-1]))
        extra = radius(mid_t, mid_b, (0.0, 10.0), 0.3, 0.7) - half
        extra = cfg.k_torso * float(np.clip(extra, cfg.r_torso[0] * T, cfg.r_torso[1] * T))
        torso = _Torso(poly, extra)
    return segs, torso


def _facing(p: np.ndarray, ok: np.ndarray) -> np.ndarray | None:
    """The face's offset from the neck, perpendicular to the torso axis (pixels): where the front is.

    In a side view the nose is well in front of the shoulder-hip line; in a frontal view the offset
    is small. None without a nose (or eyes) and a torso axis.
    """
    face = [j for j in (NOSE, LEYE, REYE) if ok[j]]
    sh = [j for j in (LSH, RSH) if ok[j]]
    hp = [j for j in (LHIP, RHIP) if ok[j]]
    if not face or not sh or not hp:
        return None
    top, bot = p[sh].mean(0), p[hp].mean(0)
    axis = bot - top
    n = np.linalg.norm(axis)
    if n < 1e-6:
        return None
    axis = axis / n
    off = p[face].mean(0) - top
    return off - (off @ axis) * axis


def _away(pts: list[np.ndarray], other: np.ndarray | None, default: np.ndarray) -> np.ndarray:
    """Unit vector perpendicular to the line through ``pts`` (two points) pointing away from ``other``.

    With one point, or points too close together, the direction from ``other`` to the points; with
    neither, ``default``.
    """
    mid = np.mean(pts, 0)
    if len(pts) == 2:
        d = pts[1] - pts[0]
        n = np.linalg.norm(d)
        if n > 1e-6:
            u = np.array([-d[1], d[0]]) / n
            ref = (mid - other) if other is not None else default
            return u if u @ ref >= 0 else -u
    if other is not None:
        d = mid - other
        n = np.linalg.norm(d)
        if n > 1e-6:
            return d / n
    return default


def _seg_cost(px: np.ndarray, py: np.ndarray, s: _Seg, cfg: PartsConfig, T: float) -> np.ndarray:
    alpha = cfg.alpha
    dx, dy = float(s.b[0] - s.a[0]), float(s.b[1] - s.a[1])
    qx, qy = px - np.float32(s.a[0]), py - np.float32(s.a[1])
    L2 = dx * dx + dy * dy
    if L2 < 1e-12:
        d = np.hypot(qx, qy)
        t = tc = None
    else:
        t = (qx * np.float32(dx) + qy * np.float32(dy)) * np.float32(1.0 / L2)
        tc = np.clip(t, 0.0, 1.0)
        d = np.hypot(qx - tc * np.float32(dx), qy - tc * np.float32(dy))
    if tc is None or s.radius_b == s.radius:
        c = d - np.float32(s.radius)
    else:
        c = d - (np.float32(s.radius) + np.float32(s.radius_b - s.radius) * tc)
    if s.cut and t is not None:
        L = np.float32(np.sqrt(L2))
        s0 = np.float32(s.cut_off)
        if s.cut_w is not None and s.cut_tilt:
            s0 = s0 + np.float32(s.cut_tilt) * (qx * np.float32(s.cut_w[0]) + qy * np.float32(s.cut_w[1]))
        c += np.float32(s.cut) * np.maximum(s0 - t * L, 0.0)
    if alpha:
        c /= np.float32(max(s.radius_b, 1e-3) ** alpha)
    if s.vis is not None and (cfg.layer_gap or cfg.occ_gap):
        va, vb = s.vis
        w = np.float32(va) if (tc is None or va == vb) else np.float32(va) + np.float32(vb - va) * tc
        c = c - np.float32(cfg.layer_gap * T) * w * (c < 0) + np.float32(cfg.occ_gap * T) * (1 - w)
    return c


def parts_from_keypoints(
    silhouette: np.ndarray, keypoints: np.ndarray, config: PartsConfig | None = None
) -> np.ndarray:
    """(H, W) uint8 six-part labels (1..6, FORMAT.md) for every pixel of ``silhouette``; 0 elsewhere.

    ``silhouette``: (H, W), anything nonzero / True is the person. ``keypoints``: (17, 3) COCO-17
    (x, y, v) in pixels of the same image (pixel centres at (j + 0.5, i + 0.5)). ``config``: the
    geometry (``PartsConfig()`` by default). Only the silhouette's bounding box is processed and
    memory is O(silhouette pixels). Raises ``ValueError`` for arrays of the wrong shape.
    """
    cfg = config or PartsConfig()
    sil = np.asarray(silhouette).astype(bool)
    if sil.ndim != 2:
        raise ValueError(f"silhouette: expected an (H, W) array, got shape {sil.shape}")
    kp = np.asarray(keypoints, np.float64)
    if kp.shape != (17, 3):
        raise ValueError(f"keypoints: expected shape (17, 3), got {kp.shape}")
    H, W = sil.shape
    out = np.zeros((H, W), np.uint8)
    rows = np.flatnonzero(sil.any(1))
    if len(rows) == 0:
        return out
    cols = np.flatnonzero(sil.any(0))
    i0, i1, j0, j1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    crop = sil[i0:i1, j0:j1]
    ii, jj = np.nonzero(crop)
    px = (jj + (j0 + 0.5)).astype(np.float32)
    py = (ii + (i0 + 0.5)).astype(np.float32)
    p = kp[:, :2]
    far = 10.0 * max(H, W)  # keypoints this far outside the image carry no usable signal
    usable = np.isfinite(kp).all(1) & (np.abs(p - [W / 2, H / 2]) < far).all(1)
    vis = np.where(usable, np.clip(np.round(kp[:, 2]), 0, 2), 0).astype(int)
    T = _body_scale(p, vis > 0, len(px))
    rad = _Radius(crop, i0, j0)
    segs, torso = _skeleton(p, vis, rad, T, cfg)
    if not segs and torso is None:  # nothing known: the whole silhouette is torso
        out[i0 + ii, j0 + jj] = TORSO
        return out
    # streaming argmin over parts (memory O(pixels)); ties go to the lower label, as np.argmin
    if torso is not None:
        best = _poly_signed_dist(px, py, torso.poly) - np.float32(torso.extra)
        if cfg.alpha:
            best /= np.float32(max(torso.extra, 1.0) ** cfg.alpha)
    else:  # no shoulder and no hip: pixels outside every known part are torso
        best = np.zeros(len(px), np.float32)
    best = np.where(np.isnan(best), np.float32(np.inf), best)
    lab = np.full(len(px), TORSO, np.uint8)
    for part in (HEAD, TORSO, LARM, RARM, LLEG, RLEG):
        mine = [s for s in segs if s.part == part]
        if not mine:
            continue
        c = _seg_cost(px, py, mine[0], cfg, T)
        for s in mine[1:]:
            np.minimum(c, _seg_cost(px, py, s, cfg, T), out=c)
        better = (c < best) | ((c == best) & (part < lab))
        best = np.where(better, c, best)
        lab[better] = part
    out[i0 + ii, j0 + jj] = lab
    return out
