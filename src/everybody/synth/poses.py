"""Plausible random body poses for Anny's 22 body joints (synthetic world).

Parameterisation
----------------
Anny's ``local-ref`` pose is, per joint, a rotation in world-aligned axes of the reference A-pose
that composes with the parent's (a child's delta acts in its parent's moving frame). Anny frame:
Z up, the body faces -Y, the subject's left is +X. Measured conventions (rotation +theta about):

* X on the spine, neck and head: forward flexion; on the thigh: extension (so hip flexion is -X);
  on the shin: knee flexion; on the foot: plantar flexion.
* Y on the spine: lateral bend to the subject's left; Z: twist.

Poses are sampled as anatomical angles (degrees), clamped to per-joint limits, then turned into
joint rotations:

* ball joints (shoulder, hip): a target bone direction in the parent's frame, reached from the
  A-pose direction by the minimal ("swing") rotation, then a twist about the new direction. Arm
  directions come from either (flexion, abduction) or (elevation from hanging, plane of
  elevation: 0 sideways, 90 forward); leg directions from (flexion, abduction).
* hinge joints: elbow flexion about the axis normal to upper arm and forearm in the A-pose
  (relative to the A-pose's own ~40 degree flexion), knee flexion about X, plus small forearm
  pronation, wrist flexion/deviation, ankle flexion/inversion.
* spine (5 joints) and neck/head: flexion, lateral bend and twist spread over the joints.
* right-side joints use the left side's construction mirrored through the sagittal plane
  (rotation vector (x, y, z) -> (x, -y, -z)); the A-pose is left/right symmetric.

Families (``PoseConfig.family_weights``, order ``FAMILIES``): standing, walking (hip/knee/arm swing
driven by one gait phase, arms opposite to legs), sitting (hips and knees about 90 degrees, hands
often on the lap), arms raised (one or both arms elevated 90-175 degrees), bending (pelvis pitched
forward with the legs kept near vertical, spine flexed, arms hanging). Left and right limbs are
correlated within a family (shared bases plus per-side deviations, mirrored gait phases, optional
symmetric arms). The root rotation is ``upright_orient`` composed with the pelvis tilt: the body
stands upright facing an OpenCV camera, so a view rotation (``view_rotation``: yaw about the
vertical camera axis, then mild pitch and roll) composes on the left: ``R_root = R_view R_root``.

This is the "standard" distribution of every split made today (``SynthConfig(poses="standard")``,
including the test splits). ``poses_wide.WidePoseSampler`` subclasses ``PoseSampler`` for the
"wide" distribution (fifteen families, wider limits and views); the class attributes
``families``, ``num_uniforms``, ``limits`` and ``sticky_family`` are what it overrides.

Self-intersection
-----------------
``PoseSampler.self_intersecting`` rejects gross interpenetration on the posed mesh: query points
(forearm + hand vertices of each arm, shin + foot vertices of each leg, subsampled to 115-160
each) are tested against target vertices (half the torso's and a quarter of both legs' vertices
for arms, half of the other leg's for legs). A query point
penetrates when, for its nearest target vertex t with outward vertex normal n, (q - t) . n <
-``penetration_tol_m`` (default 2 cm inside). A body with ``min_penetrating_points`` or more
penetrating points is rejected; ``sample_poses`` redraws rejected bodies (each from its own random
stream) for up to ``max_rounds`` rounds, then falls back to a conservative standing pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import roma
import torch
from torch import Tensor

from everybody.body.base import BodyOutput
from everybody.body.parts import NUM_PARTS
from everybody.body.surface import vertex_normals
from everybody.synth.pose_geometry import (
    DEG,
    Cursor,
    Draw,
    apply_view,
    compose,
    dir_elev_plane,
    dir_flex_abd,
    dominant_bone_names,
    elev_plane_of,
    merge_families,
    mirror,
    side_vertices,
    swing,
    view_rotation,
)

__all__ = [
    "FAMILIES",
    "LIMITS",
    "NUM_POSE_UNIFORMS",
    "NUM_VIEW_UNIFORMS",
    "PoseConfig",
    "PoseSampler",
    "sample_view",
    "sample_poses",
]

FAMILIES: tuple[str, ...] = ("standing", "walking", "sitting", "arms_raised", "bending")
NUM_POSE_UNIFORMS = 160  # uniforms consumed per candidate pose (fixed layout, see Cursor)
NUM_VIEW_UNIFORMS = 3


# bone-name keys of the limb ends tested for self-intersection (``_intersection_sets``)
ARM_KEYS = ("lowerarm", "wrist", "finger", "metacarpal")
LEG_KEYS = ("lowerleg", "foot", "toe")


@dataclass
class PoseConfig:
    """Pose and view distribution. Angles in degrees, lengths in metres."""

    family_weights: tuple[float, ...] = (0.3, 0.25, 0.15, 0.15, 0.15)  # FAMILIES order
    yaw_range: tuple[float, float] = (-180.0, 180.0)  # about the camera's vertical axis
    pitch_max: float = 15.0  # |pitch| (about camera x) uniform up to this
    roll_max: float = 8.0  # |roll| (about camera z) uniform up to this
    penetration_tol_m: float = 0.02
    min_penetrating_points: int = 2
    max_rounds: int = 8
    families: tuple[str, ...] = FAMILIES  # the sampler's family names (poses_wide.WIDE_FAMILIES there)

    def __post_init__(self) -> None:
        w = tuple(float(x) for x in self.family_weights)
        fams = tuple(self.families)
        if len(w) != len(fams) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(
                f"PoseConfig.family_weights: expected {len(fams)} non-negative weights "
                f"({', '.join(fams)}) with a positive sum, got {self.family_weights}"
            )
        if self.yaw_range[0] > self.yaw_range[1]:
            raise ValueError(f"PoseConfig.yaw_range: expected lo <= hi, got {self.yaw_range}")
        if not (0 <= self.pitch_max <= 90 and 0 <= self.roll_max <= 90):
            raise ValueError(
                f"PoseConfig.pitch_max/roll_max: expected 0..90, got {self.pitch_max}, {self.roll_max}"
            )
        if self.penetration_tol_m < 0:
            raise ValueError(f"PoseConfig.penetration_tol_m: expected >= 0, got {self.penetration_tol_m}")
        if self.max_rounds < 1 or self.min_penetrating_points < 1:
            raise ValueError("PoseConfig.max_rounds and min_penetrating_points must be >= 1")


# Anatomical limits (degrees), applied after every family.
LIMITS: dict[str, tuple[float, float]] = {
    "hip_flex": (-30.0, 130.0),
    "hip_abd": (-25.0, 60.0),
    "hip_twist": (-35.0, 35.0),
    "knee": (0.0, 150.0),
    "ankle_flex": (-25.0, 45.0),
    "ankle_inv": (-15.0, 15.0),
    "arm_elev": (0.0, 178.0),
    "arm_plane": (-180.0, 140.0),
    "arm_twist": (-50.0, 50.0),
    "elbow": (0.0, 150.0),
    "forearm_twist": (-40.0, 40.0),
    "wrist_flex": (-60.0, 60.0),
    "wrist_dev": (-20.0, 25.0),
    "clav_elev": (-5.0, 25.0),
    "clav_prot": (-15.0, 15.0),
    "spine_flex": (-30.0, 60.0),
    "spine_lat": (-30.0, 30.0),
    "spine_twist": (-40.0, 40.0),
    "neck_flex": (-40.0, 45.0),
    "neck_lat": (-30.0, 30.0),
    "neck_twist": (-60.0, 60.0),
    "pelvis_pitch": (-20.0, 85.0),
    "pelvis_roll": (-10.0, 10.0),
}

_SPINE_WEIGHTS = (0.1, 0.2, 0.25, 0.25, 0.2)  # spine05 .. spine01


class PoseSampler:
    """Turns uniforms into plausible Anny poses (B, 22, 3); see the module docstring.

    Class attributes (overridden by ``poses_wide.WidePoseSampler``): ``families`` (names, in the
    order of ``PoseConfig.family_weights``), ``num_uniforms`` (uniforms per candidate pose),
    ``limits`` (anatomical limits in degrees).
    """

    families: tuple[str, ...] = FAMILIES
    num_uniforms: int = NUM_POSE_UNIFORMS
    limits: dict[str, tuple[float, float]] = LIMITS
    sticky_family: bool = False  # sample_poses redraws a rejected pose in its first family

    # the angles every family starts from, drawn in this order (degrees, uniform): trunk, then per side L, R
    COMMON_RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "spine_flex": (-8, 15), "spine_lat": (-8, 8), "spine_twist": (-15, 15), "neck_flex": (-15, 20),
        "neck_lat": (-10, 10), "neck_twist": (-45, 45), "pelvis_pitch": (-5, 5), "pelvis_roll": (-4, 4),
    }  # fmt: skip
    COMMON_SIDE_RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "clav_elev": (-3, 8), "clav_prot": (-8, 8), "arm_twist": (-35, 35), "elbow": (5, 70),
        "forearm_twist": (-30, 30), "wrist_flex": (-35, 35), "wrist_dev": (-12, 15), "hip_twist": (-15, 15),
        "ankle_flex": (-10, 15), "ankle_inv": (-8, 8),
    }  # fmt: skip

    def __init__(self, model: torch.nn.Module, config: PoseConfig | None = None) -> None:
        self.config = config or PoseConfig(families=self.families)
        if tuple(self.config.families) != self.families:
            raise ValueError(
                f"PoseConfig.families: {type(self).__name__} samples {self.families}, "
                f"got {tuple(self.config.families)}"
            )
        self.model = model
        names = list(model.joint_names)
        self.jidx = {n: i for i, n in enumerate(names)}
        need = ["root", "spine05", "spine01", "neck01", "head", "clavicle.L", "upperarm01.L", "lowerarm01.L",
                "wrist.L", "upperleg01.L", "lowerleg01.L", "foot.L", "foot.R"]  # fmt: skip
        missing = [n for n in need if n not in self.jidx]
        if missing or len(names) != 22:
            raise ValueError(f"model.joint_names: expected Anny's 22 body joints, missing {missing}")
        dtype = model.upright_orient.dtype
        self.dtype = dtype
        w = torch.tensor(self.config.family_weights, dtype=torch.float64)
        self._family_cdf = (w.cumsum(0) / w.sum()).to(dtype)
        self._reference_directions()
        self._intersection_sets()

    # -- model-derived constants ---------------------------------------------------------------
    def _reference_directions(self) -> None:
        """Left-side bone directions of the mean body in the zero (A-) pose, Anny frame."""
        m = self.model
        raw = m.raw
        labels = list(raw.bone_labels)
        with torch.no_grad():
            out = raw(m.bone_transforms(m.zero_pose(1)), phenotype_kwargs=m.mean_shape(1)[:, :6])
        heads = out["bone_poses"][0, :, :3, 3].to(self.dtype)

        def d(a: str, b: str) -> Tensor:
            v = heads[labels.index(b)] - heads[labels.index(a)]
            return v / v.norm()

        self.d_upperarm = d("upperarm01.L", "lowerarm01.L")
        self.d_forearm = d("lowerarm01.L", "wrist.L")
        self.d_thigh = d("upperleg01.L", "lowerleg01.L")
        self.d_shin = d("lowerleg01.L", "foot.L")
        n = torch.linalg.cross(self.d_upperarm, self.d_forearm, dim=-1)
        self.elbow_axis = n / n.norm()
        self.wrist_dev_axis = torch.linalg.cross(self.d_forearm, self.elbow_axis, dim=-1)
        self.elbow_ref = torch.rad2deg(torch.acos((self.d_upperarm @ self.d_forearm).clamp(-1, 1)))
        # knee flexion of the A-pose: signed angle of the shin behind the thigh, about +X
        t, s = self.d_thigh, self.d_shin
        self.knee_ref = torch.rad2deg(torch.atan2(s[1], -s[2]) - torch.atan2(t[1], -t[2]))

    def _collision_sources(self) -> tuple[Callable[[str, tuple[str, ...], int], Tensor], list[Tensor]]:
        """``query(side, bone keys, stride)``: every stride-th vertex of that side's bones whose names
        contain a key; and the vertex ids of each of the six parts (``body.parts`` order)."""
        query = partial(side_vertices, dominant_bone_names(self.model.raw))
        parts = self.model.vertex_parts
        return query, [torch.nonzero(parts == k)[:, 0] for k in range(NUM_PARTS)]

    def _intersection_sets(self) -> None:
        query, (_, torso, _, _, leg_l, leg_r) = self._collision_sources()
        arm_targets = torch.cat([torso[::2], leg_l[::4], leg_r[::4]])
        self._tests = [
            (query("L", ARM_KEYS, 16), arm_targets),
            (query("R", ARM_KEYS, 16), arm_targets),
            (query("L", LEG_KEYS, 8), leg_r[::2]),
            (query("R", LEG_KEYS, 8), leg_l[::2]),
        ]

    # -- sampling ----------------------------------------------------------------------------
    def family_of(self, u: Tensor) -> Tensor:
        """Family index (B,) of uniforms (B,): inverse CDF of ``family_weights``."""
        return torch.searchsorted(self._family_cdf, u.contiguous(), right=True).clamp_max(
            len(self.families) - 1
        )

    def from_uniforms(self, u: Tensor, safe: bool = False) -> tuple[Tensor, Tensor]:
        """(B, num_uniforms) uniforms -> (pose (B, 22, 3) upright facing the camera, family (B,)).

        ``safe=True`` gives the conservative fallback (standing, arms away from the body); its family
        index is -1.
        """
        if u.ndim != 2 or u.shape[1] != self.num_uniforms:
            raise ValueError(f"u: expected (B, {self.num_uniforms}) uniforms, got {tuple(u.shape)}")
        u = u.to(self.dtype)
        cur = Cursor(u)
        fam = self.family_of(cur.take())
        base = self._common(cur)
        fams = self._families(cur)
        if safe:
            params = self._safe(cur, base)
            fam = torch.full_like(fam, -1)
        else:
            params = merge_families(base, fams, fam)
        return self._to_pose(params), fam

    def _families(self, cur: Cursor) -> list[dict[str, Tensor]]:
        """Each family's angles, in ``FAMILIES`` order (drawn in that order from ``cur``)."""
        return [self._standing(cur), self._walking(cur), self._sitting(cur), self._arms_raised(cur),
                self._bending(cur)]  # fmt: skip

    def _common_draw(self, c: Cursor) -> dict[str, Tensor]:
        """The ``COMMON_RANGES`` and ``COMMON_SIDE_RANGES`` angles, drawn in table order."""
        p = {k: c.U(lo, hi) for k, (lo, hi) in self.COMMON_RANGES.items()}
        for s in "LR":
            p.update({f"{k}_{s}": c.U(lo, hi) for k, (lo, hi) in self.COMMON_SIDE_RANGES.items()})
        return p

    def _common(self, c: Cursor) -> dict[str, Tensor]:
        p = self._common_draw(c)
        legs, arms = self._standing_legs(c), self._standing_arms(c)
        p.update(legs)
        p.update(arms)
        return p

    def _standing_legs(self, c: Cursor) -> dict[str, Tensor]:
        base = c.U(-5, 12)
        p = {}
        for s in "LR":
            p[f"hip_flex_{s}"] = base + c.U(-8, 8)
            p[f"hip_abd_{s}"] = c.U(-3, 15)
            p[f"knee_{s}"] = c.U(0, 20) + 0.5 * p[f"hip_flex_{s}"].clamp_min(0)
        return p

    def _standing_arms(self, c: Cursor) -> dict[str, Tensor]:
        sym = c.take() < 0.5
        fl, ab = c.U(-25, 45), c.U(5, 45)
        fr, ar = c.U(-25, 45), c.U(5, 45)
        fr = torch.where(sym, fl + c.U(-5, 5), fr)
        ar = torch.where(sym, ab + c.U(-5, 5), ar)
        return {"arm_dir_L": dir_flex_abd(fl, ab), "arm_dir_R": dir_flex_abd(fr, ar)}

    def _standing(self, c: Cursor) -> dict[str, Tensor]:
        return {}  # the common parameters are the standing family

    def _walking(self, c: Cursor) -> dict[str, Tensor]:
        phase = c.U(0, 2 * math.pi)
        amp = c.U(15, 35)
        knee_amp = c.U(15, 50)
        arm_gain = c.U(0.4, 1.0)
        p: dict[str, Tensor] = {
            "spine_flex": c.U(0, 10),
            "spine_twist": c.U(-5, 5) - 0.2 * amp * torch.sin(phase),
        }
        for s, sign in (("L", 1.0), ("R", -1.0)):
            sw = sign * torch.sin(phase)
            p[f"hip_flex_{s}"] = 5 + amp * sw
            p[f"hip_abd_{s}"] = c.U(0, 8)
            leg_phase = phase + (1.2 if s == "L" else 1.2 + math.pi)
            p[f"knee_{s}"] = 5 + knee_amp * (0.5 + 0.5 * torch.sin(leg_phase))
            p[f"arm_dir_{s}"] = dir_flex_abd(5 - arm_gain * amp * sw, c.U(5, 20))
            p[f"elbow_{s}"] = c.U(10, 50)
        return p

    def _sitting(self, c: Cursor) -> dict[str, Tensor]:
        hip, knee = c.U(70, 105), c.U(60, 110)
        lap = c.take() < 0.5
        p: dict[str, Tensor] = {"spine_flex": c.U(-10, 25), "pelvis_pitch": c.U(-15, 5)}
        for s in "LR":
            p[f"hip_flex_{s}"] = hip + c.U(-10, 10)
            p[f"hip_abd_{s}"] = c.U(0, 25)
            p[f"knee_{s}"] = knee + c.U(-15, 15)
            p[f"ankle_flex_{s}"] = c.U(-10, 20)
            lap_dir = dir_flex_abd(c.U(20, 60), c.U(5, 25))
            free_dir = dir_flex_abd(c.U(-20, 45), c.U(5, 45))
            p[f"arm_dir_{s}"] = torch.where(lap[:, None], lap_dir, free_dir)
            p[f"elbow_{s}"] = torch.where(lap, c.U(30, 90), c.U(5, 70))
        return p

    def _arms_raised(self, c: Cursor) -> dict[str, Tensor]:
        which = c.take()
        raise_l = (which < 0.75)[:, None]
        raise_r = ((which < 0.5) | (which >= 0.75))[:, None]
        p: dict[str, Tensor] = {}
        rest = self._standing_arms(c)
        for s, flag in (("L", raise_l), ("R", raise_r)):
            up = dir_elev_plane(c.U(90, 175), c.U(-20, 100))
            p[f"arm_dir_{s}"] = torch.where(flag, up, rest[f"arm_dir_{s}"])
            p[f"elbow_{s}"] = torch.where(flag[:, 0], c.U(0, 110), c.U(5, 70))
            p[f"arm_twist_{s}"] = c.U(-40, 40)
        return p

    def _bending(self, c: Cursor) -> dict[str, Tensor]:
        pitch = c.U(20, 75)
        spine = c.U(0, 35)
        hip, knee = pitch + c.U(-10, 20), c.U(0, 35)
        hang = (pitch + spine) * c.U(0.7, 1.05)
        p: dict[str, Tensor] = {"pelvis_pitch": pitch, "spine_flex": spine, "neck_flex": c.U(-35, 5)}
        for s in "LR":
            p[f"hip_flex_{s}"] = hip + c.U(-5, 5)
            p[f"hip_abd_{s}"] = c.U(0, 12)
            p[f"knee_{s}"] = knee + c.U(-5, 5)
            p[f"arm_dir_{s}"] = dir_flex_abd(hang + c.U(-10, 10), c.U(0, 20))
            p[f"elbow_{s}"] = c.U(5, 50)
        return p

    def _safe(self, c: Cursor, base: dict[str, Tensor]) -> dict[str, Tensor]:
        p = {k: v for k, v in base.items()}
        for s in "LR":
            p[f"arm_dir_{s}"] = dir_flex_abd(c.U(-5, 10), c.U(35, 50))
            p[f"elbow_{s}"] = c.U(5, 20)
            p[f"hip_flex_{s}"] = c.U(-3, 8)
            p[f"hip_abd_{s}"] = c.U(3, 8)
            p[f"knee_{s}"] = c.U(0, 10)
        return p

    # -- anatomical angles -> axis-angle -------------------------------------------------------
    def _to_pose(self, p: dict[str, Tensor]) -> Tensor:
        limits = self.limits

        def lim(key: str, side: str = "") -> Tensor:
            lo, hi = limits[key]
            return p[f"{key}_{side}" if side else key].clamp(lo, hi) * DEG

        B = p["spine_flex"].shape[0]
        dt = self.dtype
        pose = torch.zeros(B, 22, 3, dtype=dt)
        J = self.jidx
        ex = torch.tensor([1.0, 0.0, 0.0], dtype=dt)
        ey = torch.tensor([0.0, 1.0, 0.0], dtype=dt)
        ez = torch.tensor([0.0, 0.0, 1.0], dtype=dt)

        # pelvis: upright, facing the camera, tilted forward by pelvis_pitch
        pelvis = compose(lim("pelvis_pitch")[:, None] * ex, lim("pelvis_roll")[:, None] * ey)
        up = self.model.upright_orient.to(dt).expand(B, 3)
        pose[:, J["root"]] = compose(up, pelvis)
        spine = torch.stack([lim("spine_flex"), lim("spine_lat"), lim("spine_twist")], -1)
        for k, name in enumerate(("spine05", "spine04", "spine03", "spine02", "spine01")):
            pose[:, J[name]] = spine * _SPINE_WEIGHTS[k]
        neck = torch.stack([lim("neck_flex"), lim("neck_lat"), lim("neck_twist")], -1)
        pose[:, J["neck01"]] = neck * neck.new_tensor([0.5, 0.5, 0.4])
        pose[:, J["head"]] = neck * neck.new_tensor([0.5, 0.5, 0.6])

        for s in "LR":
            d = p[f"arm_dir_{s}"]
            d = d / d.norm(dim=-1, keepdim=True)
            elev, plane = elev_plane_of(d)
            # shoulder limits: extension (arm behind the body) at most 70 degrees, horizontal
            # adduction across the chest at most 140 degrees once the arm is raised
            elev = torch.where(plane < -30, elev.clamp(max=70), elev.clamp(max=limits["arm_elev"][1]))
            plane = torch.where(elev > 30, plane.clamp(max=limits["arm_plane"][1]), plane)
            d = dir_elev_plane(elev, plane)
            clav_elev = lim("clav_elev", s) + 0.2 * (elev - 80).clamp_min(0) * DEG
            clav = torch.stack([torch.zeros_like(clav_elev), -clav_elev, -lim("clav_prot", s)], -1)
            # the upper arm's delta acts in the clavicle's frame: aim there so the arm reaches d
            d = (roma.rotvec_to_rotmat(clav).transpose(-1, -2) @ d[..., None])[..., 0]
            upper = compose(d * lim("arm_twist", s)[:, None], swing(self.d_upperarm, d))
            elbow = compose(
                self.elbow_axis * (lim("elbow", s) - self.elbow_ref * DEG)[:, None],
                self.d_forearm * lim("forearm_twist", s)[:, None],
            )
            wrist = compose(
                self.elbow_axis * lim("wrist_flex", s)[:, None],
                self.wrist_dev_axis * lim("wrist_dev", s)[:, None],
            )
            thigh = dir_flex_abd(lim("hip_flex", s) / DEG, lim("hip_abd", s) / DEG)
            hip = compose(thigh * lim("hip_twist", s)[:, None], swing(self.d_thigh, thigh))
            knee = ex * (lim("knee", s) - self.knee_ref * DEG)[:, None]
            ankle = compose(ex * lim("ankle_flex", s)[:, None], ez * lim("ankle_inv", s)[:, None])
            rots = {
                "clavicle": clav, "upperarm01": upper, "lowerarm01": elbow, "wrist": wrist,
                "upperleg01": hip, "lowerleg01": knee, "foot": ankle,
            }  # fmt: skip
            for name, rv in rots.items():
                pose[:, J[f"{name}.{s}"]] = rv if s == "L" else mirror(rv)
        return pose

    # -- self-intersection ---------------------------------------------------------------------
    def self_intersecting(self, vertices: Tensor, normals: Tensor | None = None) -> Tensor:
        """(B, N, 3) posed full mesh -> (B,) bool: gross interpenetration (module docstring)."""
        if normals is None:
            normals = vertex_normals(vertices, self.model.faces)
        tol = self.config.penetration_tol_m
        count = torch.zeros(vertices.shape[0], dtype=torch.long)
        for q_idx, t_idx in self._tests:
            q = vertices[:, q_idx]
            t = vertices[:, t_idx]
            n = normals[:, t_idx]
            nn = torch.cdist(q, t).argmin(-1)  # (B, Q)
            tt = t.gather(1, nn[..., None].expand(-1, -1, 3))
            tn = n.gather(1, nn[..., None].expand(-1, -1, 3))
            depth = -((q - tt) * tn).sum(-1)
            count += (depth > tol).sum(-1)
        return count >= self.config.min_penetrating_points


def sample_view(u: Tensor, config: PoseConfig) -> tuple[Tensor, Tensor]:
    """(B, 3) uniforms -> (R (B, 3, 3), angles (B, 3) yaw, pitch, roll in degrees)."""
    yaw = config.yaw_range[0] + (config.yaw_range[1] - config.yaw_range[0]) * u[:, 0]
    pitch = config.pitch_max * (2 * u[:, 1] - 1)
    roll = config.roll_max * (2 * u[:, 2] - 1)
    ang = torch.stack([yaw, pitch, roll], -1)
    return view_rotation(yaw * DEG, pitch * DEG, roll * DEG), ang


def sample_poses(
    sampler: PoseSampler, shape: Tensor, view: Tensor, draw: Draw
) -> tuple[Tensor, Tensor, BodyOutput, Tensor, Tensor]:
    """Sample one non-self-intersecting pose per body.

    shape (B, S), view (B, 3, 3) camera-frame rotations; ``draw(idx, (sampler.num_uniforms,))`` gives
    the candidate uniforms of items ``idx``. Returns (pose (B, 22, 3) with the view composed, family
    (B,) (-1 = fallback), the model output of the accepted poses (no translation), rounds (B,),
    vertex normals (B, N, 3) of the accepted meshes). With ``sampler.sticky_family`` a rejected
    body is redrawn in the family of its first round (the family uniform of round 1 replaces
    later rounds'), so rejection does not skew the family weights.
    """
    model = sampler.model
    B = shape.shape[0]
    pose = torch.zeros(B, 22, 3, dtype=sampler.dtype)
    family = torch.zeros(B, dtype=torch.long)
    rounds = torch.zeros(B, dtype=torch.long)
    verts = joints = rest = None
    pending = torch.arange(B)
    R = sampler.config.max_rounds
    for r in range(R + 1):
        if pending.numel() == 0:
            break
        u = draw(pending, (sampler.num_uniforms,))
        if sampler.sticky_family:
            if r == 0:
                first_family_u = u[:, 0].clone()  # pending is every item in round 0
            else:
                u[:, 0] = first_family_u[pending]
        cand, fam = sampler.from_uniforms(u, safe=(r == R))
        cand = apply_view(cand, view[pending])
        with torch.no_grad():
            out = model(cand, shape[pending])
        nrm = vertex_normals(out.vertices, model.faces)
        ok = (
            torch.ones(pending.numel(), dtype=torch.bool)
            if r == R
            else ~sampler.self_intersecting(out.vertices, nrm)
        )
        if verts is None:
            verts = torch.zeros(B, *out.vertices.shape[1:], dtype=out.vertices.dtype)
            normals = torch.zeros_like(verts)
            joints = torch.zeros(B, *out.joints.shape[1:], dtype=out.joints.dtype)
            rest = torch.zeros(B, *out.rest_vertices.shape[1:], dtype=out.rest_vertices.dtype)
        done = pending[ok]
        pose[done], family[done], rounds[done] = cand[ok], fam[ok], r + 1
        verts[done], joints[done], rest[done] = out.vertices[ok], out.joints[ok], out.rest_vertices[ok]
        normals[done] = nrm[ok]
        pending = pending[~ok]
    assert verts is not None and joints is not None and rest is not None
    return pose, family, BodyOutput(vertices=verts, joints=joints, rest_vertices=rest), rounds, normals
