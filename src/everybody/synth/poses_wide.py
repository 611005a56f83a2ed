"""The "wide" pose distribution of the synthetic world (``SynthConfig(poses="wide")``).

Same parameterisation, conventions and construction as ``poses.py`` (anatomical angles in
degrees, clamped to per-joint limits, turned into Anny ``local-ref`` rotations; Anny frame Z up,
the body faces -Y, the subject's left is +X; right limbs mirrored from the left construction),
with fifteen families instead of five, broader shared ranges, wider anatomical limits where the
new families need them, and more self-intersection queries.

How the sampler covers pose space
---------------------------------
No motion-capture library is available offline, so coverage comes from hand-written families,
each a box of anatomical angles (uniform per angle, often with a left/right "lead" side drawn
per sample), plus a shared base of broad per-joint ranges that every family starts from:

* shared base (``_common``): spine flexion -10..20, lateral bend +-12, twist +-25; neck flexion
  -25..30, bend +-15, twist +-60; pelvis pitch/roll +-6; per side: shoulder twist +-40, elbow
  5..90, forearm pronation +-40, wrist flexion +-45, deviation -15..20, hip twist +-20, ankle
  flexion -15..20, inversion +-10; arms at the sides (flexion -35..60, abduction 5..60), legs
  standing (hip flexion -5..12 plus per-side jitter, knees 0..20 plus half the hip flexion).
* today's five families (``poses.py``: standing, walking, sitting on a chair, arms raised,
  bending), drawn by the same code on the broader base;
* sport: ``running`` (front thigh 35..85 degrees with knee 30..110, rear hip extension to -30
  with knee 20..110, forward lean, elbows 60..110 swinging opposite to the legs), ``kicking``
  (front kicks: hip flexion 60..125 with the knee 0..45 and a backward lean; side kicks: hip
  abduction 35..60 with a lateral bend away from the kick; arms out for balance), ``lunge``
  (front hip 65..100 with the shin near vertical, rear hip -30..-10 with knee 0..90, arms at
  the sides or overhead), ``throwing`` (throwing arm cocked behind the head: elevation
  100..170, plane -30..30, elbow 40..120, external rotation; the other arm forward; trunk
  twisted 15..40 towards the throwing side; stride with the opposite leg forward);
* ``dance``: the broad-coverage family. Each arm independently anywhere in elevation 0..175
  x plane -30..130 (the shoulder's reachable cone, see below) with elbows 0..140; a supporting
  leg and a free leg (hip -25..90, abduction 0..50, knee 0..120); spine flexion -20..30,
  lateral bend and twist +-25/+-35;
* ``sitting_ground``: legs extended forward (hips 75..100, knees 0..30, leaning back, hands on
  the floor behind or on the thighs), knees drawn up (hips 100..125, knees 110..140, arms
  forward), or cross-legged (hips 55..85 abducted 35..55 and externally rotated, knees
  110..140);
* ``crouching``: pelvis pitched 15..50 forward, thighs 60..100 degrees forward of vertical,
  knees 100..145, ankles set so the feet stay roughly level (heels up where dorsiflexion runs
  out), knees apart, hands forward, on the knees or hanging;
* ``kneeling``: upright on both knees (thighs near vertical, knees 80..100, feet plantar
  flexed), sitting back on the heels (hips 70..100, knees 125..145), or on one knee (the other
  leg's thigh forward 75..100 with the shin near vertical);
* ``arms_overhead``: both arms elevated 150..178 degrees, straight, bent with the hands on or
  behind the head, or one of each, often with a lateral stretch of the spine;
* ``arms_crossed``: upper arms forward (the lead arm 50..65, the other 20..35 degrees) and out
  15..30, internally rotated 35..60 with elbows 80..115, so the forearms fold across the chest
  one in front of the other; in a quarter of the samples only one arm is across.

Limits (``WIDE_LIMITS``) are ``poses.LIMITS`` widened to the textbook ranges that the new
families reach: shoulder twist -60..80 (internal rotation about 70), ankle -30..50
(dorsiflexion 30, plantar flexion 50), hip twist +-45, pelvis pitch -25..85. The shoulder
cone rule of ``poses.py`` still applies (an arm behind the trunk is raised at most 70 degrees;
horizontal adduction across the chest at most 140 degrees once the arm is raised).

Family weights (``WIDE_FAMILY_WEIGHTS``, order ``WIDE_FAMILIES``): standing, walking 0.07 each;
sitting, arms_raised, bending 0.06 each; running, kicking, lunge 0.07 each; throwing 0.06;
dance 0.09; sitting_ground, crouching, kneeling 0.07 each; arms_overhead 0.06; arms_crossed 0.05.

How it differs from the test splits' sampler
--------------------------------------------
The standard sampler (``poses.py``, used by every split made with ``poses="standard"``,
including today's test splits) draws five everyday families with narrow shared ranges
(spine flexion -8..15, neck twist +-45, elbows 5..70, no kneeling, squatting, kicks, floor
sitting or crossed arms) and a view of full-circle yaw but pitch <= 15 and roll <= 8 degrees.
The wide sampler keeps those five families (about a third of its mass) and adds ten families
that put the hips, knees, shoulders and spine near their limits, with views of pitch up to
+-45 and roll up to +-30 degrees. ``synth.py`` adds the wide camera (shorter distances, a wider
focal range, close-ups cut at the waist or knees, occluders).

Self-intersection
-----------------
``WidePoseSampler.self_intersecting`` rejects a body on either of two tests.

1. Depth test: ``PoseSampler``'s (a query point is inside when it lies more than
   ``penetration_tol_m`` behind the outward normal of its nearest target vertex) on more
   query/target pairs: each forearm + hand against the torso, both legs, the head and the other
   arm (crossed arms, hands on the head, hugged knees), each shin + foot against the other leg
   and the torso (kneeling, sitting on the heels, cross-legged), and each thigh against the
   other thigh. A query point only counts when its nearest target vertex is within
   ``NEAR_GATE_M`` (10 cm): far from an open target patch the normal test is meaningless.
2. Mesh test, for thin parts that cannot be 2 cm deep inside anything (fingers, toes): Anny's
   own triangle-triangle collision utility (``anny.utils.collision``, warp, about 30 ms per
   body on one CPU core) on the full mesh; a body with more than ``MAX_HARD_FACES`` (8) faces
   crossing a face of a "hard" segment pair is rejected. Hard pairs: a hand with the other
   hand, the head or a shin/foot; a forearm with the head or a shin/foot; a shin/foot with the
   other shin/foot, an upper arm or a hand. Contact-prone pairs (arms against the torso,
   thighs against each other or the belly, a heel under the buttocks, a hand on a thigh or on
   the chest) are left to the depth test, whose 2 cm tolerance allows soft-tissue contact.

Rejected bodies are redrawn in the same family (``sticky_family``; up to 12 rounds) so that
rejection does not change the family weights; after that the conservative standing fallback
of ``poses.py`` is used (family "fallback" in the summaries; rare).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from everybody.body.surface import vertex_normals
from everybody.synth.pose_geometry import (
    Cursor,
    dir_elev_plane,
    dir_flex_abd,
    dominant_bones,
)
from everybody.synth.poses import ARM_KEYS, LEG_KEYS, LIMITS, PoseConfig, PoseSampler

__all__ = [
    "WIDE_FAMILIES",
    "WIDE_FAMILY_WEIGHTS",
    "WIDE_LIMITS",
    "NUM_WIDE_POSE_UNIFORMS",
    "NEAR_GATE_M",
    "MAX_HARD_FACES",
    "WidePoseSampler",
]

WIDE_FAMILIES: tuple[str, ...] = (
    "standing", "walking", "sitting", "arms_raised", "bending",
    "running", "kicking", "lunge", "throwing", "dance",
    "sitting_ground", "crouching", "kneeling", "arms_overhead", "arms_crossed",
)  # fmt: skip
WIDE_FAMILY_WEIGHTS: tuple[float, ...] = (
    0.07, 0.07, 0.06, 0.06, 0.06,
    0.07, 0.07, 0.07, 0.06, 0.09,
    0.07, 0.07, 0.07, 0.06, 0.05,
)  # fmt: skip
NUM_WIDE_POSE_UNIFORMS = 512  # uniforms per candidate pose (fixed layout; part of the wide streams)
NEAR_GATE_M = 0.10  # self-intersection: a query point farther than this from every target vertex is outside
MAX_HARD_FACES = 8  # mesh collisions: more faces crossing a "hard" segment pair than this rejects a pose
# segment classes of the mesh-collision check (left, right = +0, +1)
_HEAD, _TORSO, _UPPERARM, _FOREARM, _HAND, _THIGH, _SHANK = 0, 1, 2, 4, 6, 8, 10
_NUM_CLASSES = 12

WIDE_LIMITS: dict[str, tuple[float, float]] = {
    **LIMITS,
    "arm_twist": (-60.0, 80.0),
    "ankle_flex": (-30.0, 50.0),
    "hip_twist": (-45.0, 45.0),
    "pelvis_pitch": (-25.0, 85.0),
}


def _side(p: dict[str, Tensor], key: str, lead: Tensor, other: Tensor, lead_left: Tensor) -> None:
    """Set ``key_L`` / ``key_R`` from a lead-side value and the other side's (per sample)."""
    sel = lead_left.view(-1, *([1] * (lead.ndim - 1)))
    p[f"{key}_L"] = torch.where(sel, lead, other)
    p[f"{key}_R"] = torch.where(sel, other, lead)


class WidePoseSampler(PoseSampler):
    """The wide pose distribution (module docstring); same interface as ``PoseSampler``."""

    families = WIDE_FAMILIES
    num_uniforms = NUM_WIDE_POSE_UNIFORMS
    limits = WIDE_LIMITS
    sticky_family = True

    # wider ranges of the same angles (drawn in the same order)
    COMMON_RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "spine_flex": (-10, 20), "spine_lat": (-12, 12), "spine_twist": (-25, 25), "neck_flex": (-25, 30),
        "neck_lat": (-15, 15), "neck_twist": (-60, 60), "pelvis_pitch": (-6, 6), "pelvis_roll": (-6, 6),
    }  # fmt: skip
    COMMON_SIDE_RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "clav_elev": (-3, 12), "clav_prot": (-10, 10), "arm_twist": (-40, 40), "elbow": (5, 90),
        "forearm_twist": (-40, 40), "wrist_flex": (-45, 45), "wrist_dev": (-15, 20), "hip_twist": (-20, 20),
        "ankle_flex": (-15, 20), "ankle_inv": (-10, 10),
    }  # fmt: skip

    def __init__(self, model: torch.nn.Module, config: PoseConfig | None = None) -> None:
        cfg = config or PoseConfig(
            family_weights=WIDE_FAMILY_WEIGHTS, families=WIDE_FAMILIES, pitch_max=45.0, roll_max=30.0,
            max_rounds=12,
        )  # fmt: skip
        super().__init__(model, cfg)
        # anny.utils.collision.SelfInterpenetrationModule, built on first use
        self._collider: Any = None
        self._face_cls = self._hard = torch.zeros(0)

    # -- self-intersection sets ----------------------------------------------------------------
    def _intersection_sets(self) -> None:
        query, (head, torso, arm_l, arm_r, leg_l, leg_r) = self._collision_sources()
        body = torch.cat([torso[::2], leg_l[::4], leg_r[::4], head[::4]])
        self._tests = [
            (query("L", ARM_KEYS, 16), torch.cat([body, arm_r[::3]])),
            (query("R", ARM_KEYS, 16), torch.cat([body, arm_l[::3]])),
            (query("L", LEG_KEYS, 8), torch.cat([leg_r[::2], torso[::2]])),
            (query("R", LEG_KEYS, 8), torch.cat([leg_l[::2], torso[::2]])),
            (query("L", ("upperleg",), 6), query("R", ("upperleg",), 2)),
        ]

    # -- exact mesh collisions (Anny's collision utility) ----------------------------------------
    def _face_classes(self) -> tuple[Tensor, Tensor]:
        """(F,) segment class of each face (by its first vertex's dominant bone) and the (C, C)
        bool table of the "hard" class pairs (module docstring)."""
        raw = self.model.raw
        labels = list(raw.bone_labels)
        dominant = dominant_bones(raw)

        def cls(nm: str) -> int:
            side = 1 if nm.endswith(".R") else 0
            if any(k in nm for k in ("wrist", "finger", "metacarpal")):
                return _HAND + side
            if "lowerarm" in nm:
                return _FOREARM + side
            if "upperarm" in nm:
                return _UPPERARM + side
            if any(k in nm for k in ("lowerleg", "foot", "toe")):
                return _SHANK + side
            if "upperleg" in nm:
                return _THIGH + side
            if nm.startswith(("spine", "clavicle", "shoulder", "pelvis", "root")):
                return _TORSO
            return _HEAD

        bone_cls = torch.tensor([cls(nm) for nm in labels], dtype=torch.long)
        face_cls = bone_cls[dominant[self.model.faces.long()[:, 0]]]
        hard = torch.zeros(_NUM_CLASSES, _NUM_CLASSES, dtype=torch.bool)
        hands, shanks = [_HAND, _HAND + 1], [_SHANK, _SHANK + 1]
        for s in (0, 1):
            o = 1 - s
            hard[_HAND + s, [_HAND + o, _HEAD, *shanks]] = True
            hard[_FOREARM + s, [_HEAD, *shanks]] = True
            hard[_SHANK + s, [_SHANK + o, _UPPERARM, _UPPERARM + 1, *hands]] = True
        return face_cls, hard | hard.T

    def mesh_collisions(self, vertices: Tensor) -> Tensor:
        """(B, N, 3) posed full meshes -> (B,) long: faces that Anny's triangle-triangle test
        (``anny.utils.collision``) finds crossing a face of a "hard" segment pair."""
        if self._collider is None:
            from anny.utils.collision import SelfInterpenetrationModule

            self._collider = SelfInterpenetrationModule(self.model.raw)
            self._face_cls, self._hard = self._face_classes()
        out = torch.zeros(vertices.shape[0], dtype=torch.long)
        for b in range(vertices.shape[0]):
            hit = self._collider.detect_self_intersections(vertices[b].detach().float().cpu()).long()
            q = torch.nonzero(hit >= 0)[:, 0]
            out[b] = self._hard[self._face_cls[q], self._face_cls[hit[q]]].sum()
        return out

    def self_intersecting(self, vertices: Tensor, normals: Tensor | None = None) -> Tensor:
        """(B, N, 3) posed full mesh -> (B,) bool: gross interpenetration (module docstring).

        As ``PoseSampler.self_intersecting``, but a query point only counts when its nearest target
        vertex is within ``NEAR_GATE_M``: the target sets are open patches (a torso without
        its limbs, a leg without the hip), and far from a patch the nearest vertex's normal says
        nothing about inside or outside. Bodies that pass are then checked with
        ``mesh_collisions`` (more than ``MAX_HARD_FACES`` faces rejects).
        """
        if normals is None:
            normals = vertex_normals(vertices, self.model.faces)
        tol = self.config.penetration_tol_m
        count = torch.zeros(vertices.shape[0], dtype=torch.long)
        for q_idx, t_idx in self._tests:
            q = vertices[:, q_idx]
            t = vertices[:, t_idx]
            n = normals[:, t_idx]
            dist, nn = torch.cdist(q, t).min(-1)  # (B, Q)
            tt = t.gather(1, nn[..., None].expand(-1, -1, 3))
            tn = n.gather(1, nn[..., None].expand(-1, -1, 3))
            depth = -((q - tt) * tn).sum(-1)
            count += ((depth > tol) & (dist < NEAR_GATE_M)).sum(-1)
        bad = count >= self.config.min_penetrating_points
        rest = torch.nonzero(~bad)[:, 0]
        if rest.numel():
            bad[rest] = self.mesh_collisions(vertices[rest]) > MAX_HARD_FACES
        return bad

    # -- sampling ----------------------------------------------------------------------------
    def from_uniforms(self, u: Tensor, safe: bool = False) -> tuple[Tensor, Tensor]:
        """(B, NUM_WIDE_POSE_UNIFORMS) uniforms -> (pose (B, 22, 3) upright facing the camera,
        family (B,) index into ``WIDE_FAMILIES``; -1 for ``safe=True``, the fallback)."""
        return super().from_uniforms(u, safe)

    def _families(self, cur: Cursor) -> list[dict[str, Tensor]]:
        """Today's five families, then the wide ones, in ``WIDE_FAMILIES`` order."""
        return [*super()._families(cur), self._running(cur), self._kicking(cur), self._lunge(cur),
                self._throwing(cur), self._dance(cur), self._sitting_ground(cur), self._crouching(cur),
                self._kneeling(cur), self._arms_overhead(cur), self._arms_crossed(cur)]  # fmt: skip

    def _common(self, c: Cursor) -> dict[str, Tensor]:
        p = self._common_draw(c)
        p.update(self._standing_legs(c))
        sym = c.take() < 0.4
        fl, ab = c.U(-35, 60), c.U(5, 60)
        fr, ar = c.U(-35, 60), c.U(5, 60)
        fr = torch.where(sym, fl + c.U(-5, 5), fr)
        ar = torch.where(sym, ab + c.U(-5, 5), ar)
        p["arm_dir_L"], p["arm_dir_R"] = dir_flex_abd(fl, ab), dir_flex_abd(fr, ar)
        return p

    def _running(self, c: Cursor) -> dict[str, Tensor]:
        lead_left = c.take() < 0.5  # the lead (front) leg's side
        lean = c.U(0, 15)
        p: dict[str, Tensor] = {
            "pelvis_pitch": lean, "spine_flex": c.U(0, 15), "neck_flex": c.U(-25, 5),
        }  # fmt: skip
        front_hip, front_knee = lean + c.U(35, 85), c.U(30, 110)
        back_hip, back_knee = lean + c.U(-40, -15), c.U(20, 110)
        _side(p, "hip_flex", front_hip, back_hip, lead_left)
        _side(p, "knee", front_knee, back_knee, lead_left)
        _side(p, "hip_abd", c.U(0, 10), c.U(0, 10), lead_left)
        _side(p, "ankle_flex", c.U(-15, 15), c.U(10, 45), lead_left)
        # arms swing opposite to the legs: the lead leg's arm goes back
        _side(
            p,
            "arm_dir",
            dir_flex_abd(c.U(-45, -10), c.U(5, 20)),
            dir_flex_abd(c.U(25, 70), c.U(5, 20)),
            lead_left,
        )
        _side(p, "elbow", c.U(60, 110), c.U(60, 110), lead_left)
        twist = c.U(5, 20)
        p["spine_twist"] = torch.where(lead_left, -twist, twist)
        return p

    def _kicking(self, c: Cursor) -> dict[str, Tensor]:
        lead_left = c.take() < 0.5  # the kicking leg's side
        front = c.take() < 0.6
        p: dict[str, Tensor] = {}
        hip = torch.where(front, c.U(60, 125), c.U(10, 50))
        abd = torch.where(front, c.U(0, 25), c.U(35, 60))
        lean = c.U(0, 15)
        p["pelvis_pitch"] = torch.where(front, -lean, c.U(-5, 5))
        p["spine_flex"] = torch.where(front, c.U(-15, 5), c.U(-5, 10))
        bend = c.U(10, 30)  # side kicks: lateral bend away from the kicking leg (+Y bends to the left)
        p["spine_lat"] = torch.where(front, c.U(-8, 8), torch.where(lead_left, -bend, bend))
        _side(p, "hip_flex", hip, c.U(-5, 10), lead_left)
        _side(p, "hip_abd", abd, c.U(0, 10), lead_left)
        _side(p, "knee", c.U(0, 45), c.U(0, 15), lead_left)
        _side(p, "ankle_flex", c.U(0, 45), c.U(-10, 10), lead_left)
        for s in "LR":
            p[f"arm_dir_{s}"] = dir_flex_abd(c.U(-20, 40), c.U(20, 90))
            p[f"elbow_{s}"] = c.U(10, 90)
        return p

    def _lunge(self, c: Cursor) -> dict[str, Tensor]:
        lead_left = c.take() < 0.5  # the front leg's side
        pitch = c.U(-5, 10)
        p: dict[str, Tensor] = {"pelvis_pitch": pitch, "spine_flex": c.U(-10, 10) - pitch}
        front_hip = c.U(65, 100)
        _side(p, "hip_flex", front_hip, c.U(-30, -10), lead_left)
        _side(p, "knee", front_hip - pitch + c.U(-15, 10), c.U(0, 90), lead_left)
        _side(p, "hip_abd", c.U(0, 15), c.U(0, 10), lead_left)
        _side(p, "ankle_flex", c.U(-25, 0), c.U(10, 45), lead_left)
        up = c.take() < 0.35
        for s in "LR":
            side_dir = dir_flex_abd(c.U(-20, 40), c.U(5, 45))
            up_dir = dir_elev_plane(c.U(140, 175), c.U(20, 90))
            p[f"arm_dir_{s}"] = torch.where(up[:, None], up_dir, side_dir)
            p[f"elbow_{s}"] = torch.where(up, c.U(0, 40), c.U(5, 90))
        return p

    def _throwing(self, c: Cursor) -> dict[str, Tensor]:
        lead_left = c.take() < 0.5  # the throwing arm's side
        p: dict[str, Tensor] = {}
        cocked = dir_elev_plane(c.U(100, 170), c.U(-30, 30))
        forward = dir_elev_plane(c.U(40, 110), c.U(50, 110))
        _side(p, "arm_dir", cocked, forward, lead_left)
        _side(p, "elbow", c.U(40, 120), c.U(0, 60), lead_left)
        _side(p, "arm_twist", c.U(-60, -10), c.U(-30, 30), lead_left)
        # +Z twists the trunk to the subject's left (the left shoulder goes back)
        twist, lat = c.U(15, 40), c.U(0, 20)
        p["spine_twist"] = torch.where(lead_left, twist, -twist)
        p["spine_lat"] = torch.where(lead_left, -lat, lat)
        p["spine_flex"] = c.U(-15, 10)
        # the leg opposite to the throwing arm strides forward
        _side(p, "hip_flex", c.U(-20, 0), c.U(15, 45), lead_left)
        _side(p, "knee", c.U(5, 30), c.U(5, 30), lead_left)
        _side(p, "hip_abd", c.U(0, 12), c.U(0, 12), lead_left)
        return p

    def _dance(self, c: Cursor) -> dict[str, Tensor]:
        lead_left = c.take() < 0.5  # the free leg's side
        p: dict[str, Tensor] = {
            "spine_flex": c.U(-20, 30), "spine_lat": c.U(-25, 25), "spine_twist": c.U(-35, 35),
            "neck_flex": c.U(-30, 30), "pelvis_pitch": c.U(-10, 20), "pelvis_roll": c.U(-8, 8),
        }  # fmt: skip
        for s in "LR":
            p[f"arm_dir_{s}"] = dir_elev_plane(c.U(0, 175), c.U(-30, 130))
            p[f"elbow_{s}"] = c.U(0, 140)
            p[f"arm_twist_{s}"] = c.U(-45, 45)
        _side(p, "hip_flex", c.U(-25, 90), c.U(-10, 20), lead_left)
        _side(p, "hip_abd", c.U(0, 50), c.U(0, 15), lead_left)
        _side(p, "knee", c.U(0, 120), c.U(0, 40), lead_left)
        _side(p, "ankle_flex", c.U(0, 45), c.U(-15, 30), lead_left)
        _side(p, "hip_twist", c.U(-40, 40), c.U(-20, 20), lead_left)
        return p

    def _sitting_ground(self, c: Cursor) -> dict[str, Tensor]:
        v = c.take()
        extended, drawn = v < 0.4, (v >= 0.4) & (v < 0.7)  # else cross-legged
        back = c.U(0, 20)
        p: dict[str, Tensor] = {
            "pelvis_pitch": torch.where(extended, -back, c.U(-15, 10)),
            "spine_flex": torch.where(extended, c.U(0, 25), c.U(0, 30)),
            "neck_flex": c.U(-10, 25),
        }  # fmt: skip
        behind = c.take() < 0.5
        for s in "LR":
            hip = torch.where(extended, c.U(75, 100), torch.where(drawn, c.U(100, 125), c.U(55, 85)))
            p[f"hip_flex_{s}"] = hip
            p[f"hip_abd_{s}"] = torch.where(extended, c.U(5, 25), torch.where(drawn, c.U(5, 20), c.U(35, 55)))
            p[f"knee_{s}"] = torch.where(extended, c.U(0, 30), c.U(110, 140))
            p[f"hip_twist_{s}"] = torch.where(extended | drawn, c.U(-10, 10), c.U(25, 45))
            p[f"ankle_flex_{s}"] = c.U(-5, 35)
            # arms: hands on the floor behind (extended legs), forward around the knees, or on the lap
            floor = dir_flex_abd(c.U(-45, -25), c.U(10, 25))
            lap = dir_flex_abd(c.U(20, 60), c.U(10, 30))
            knees = dir_flex_abd(c.U(40, 80), c.U(10, 25))
            arm = torch.where((extended & behind)[:, None], floor, torch.where(drawn[:, None], knees, lap))
            p[f"arm_dir_{s}"] = arm
            p[f"elbow_{s}"] = torch.where(extended & behind, c.U(0, 20), c.U(30, 100))
        return p

    def _crouching(self, c: Cursor) -> dict[str, Tensor]:
        pitch = c.U(15, 50)
        p: dict[str, Tensor] = {"pelvis_pitch": pitch, "spine_flex": c.U(0, 35), "neck_flex": c.U(-40, 0)}
        thigh = c.U(60, 100)  # forward of vertical, world frame
        knee = c.U(100, 145)
        for s in "LR":
            p[f"hip_flex_{s}"] = pitch + thigh + c.U(-5, 5)
            p[f"hip_abd_{s}"] = c.U(5, 30)
            p[f"knee_{s}"] = knee + c.U(-5, 5)
            p[f"hip_twist_{s}"] = c.U(-25, 5)
            # foot level: plantar flexion = thigh - knee (clamped to the ankle's range: heels up)
            p[f"ankle_flex_{s}"] = thigh - knee + c.U(-10, 10)
            p[f"arm_dir_{s}"] = dir_flex_abd(c.U(10, 90), c.U(5, 35))
            p[f"elbow_{s}"] = c.U(10, 100)
        return p

    def _kneeling(self, c: Cursor) -> dict[str, Tensor]:
        v = c.take()
        upright, heels = v < 0.35, (v >= 0.35) & (v < 0.6)  # else on one knee
        lead_left = c.take() < 0.5  # one knee: the kneeling leg's side
        pitch = c.U(-5, 10)
        p: dict[str, Tensor] = {"pelvis_pitch": pitch, "spine_flex": c.U(-5, 20) - 0.5 * pitch}
        kneel_hip = torch.where(heels, c.U(70, 100), pitch + c.U(-10, 20))
        kneel_knee = torch.where(heels, c.U(125, 145), c.U(80, 100))
        kneel_ankle = c.U(25, 50)
        other_hip = torch.where(upright | heels, kneel_hip, c.U(75, 100))
        other_knee = torch.where(upright | heels, kneel_knee, other_hip - pitch + c.U(-10, 10))
        other_ankle = torch.where(upright | heels, kneel_ankle, c.U(-20, 5))
        _side(p, "hip_flex", kneel_hip, other_hip, lead_left)
        _side(p, "knee", kneel_knee, other_knee, lead_left)
        _side(p, "ankle_flex", kneel_ankle, other_ankle, lead_left)
        _side(p, "hip_abd", c.U(2, 15), c.U(2, 15), lead_left)
        return p

    def _arms_overhead(self, c: Cursor) -> dict[str, Tensor]:
        v = c.take()
        straight, bent = v < 0.4, (v >= 0.4) & (v < 0.8)  # else one of each
        bent_left = c.take() < 0.5
        p: dict[str, Tensor] = {"spine_lat": torch.where(c.take() < 0.4, c.U(-20, 20), c.U(-5, 5))}
        for s in "LR":
            is_bent = bent | (~straight & ~bent & (bent_left if s == "L" else ~bent_left))
            p[f"arm_dir_{s}"] = dir_elev_plane(c.U(150, 178), c.U(0, 90))
            p[f"elbow_{s}"] = torch.where(is_bent, c.U(90, 140), c.U(0, 30))
            p[f"arm_twist_{s}"] = c.U(-40, 40)
        return p

    def _arms_crossed(self, c: Cursor) -> dict[str, Tensor]:
        one = c.take() < 0.25  # only one arm across
        lead_left = c.take() < 0.5
        p: dict[str, Tensor] = {"spine_flex": c.U(-10, 10)}
        # the lead forearm crosses in front of (and a little above) the other one
        across = {
            "arm_dir": [dir_flex_abd(c.U(50, 65), c.U(15, 30)), dir_flex_abd(c.U(20, 35), c.U(15, 30))],
            "arm_twist": [c.U(35, 60), c.U(35, 60)],
            "elbow": [c.U(80, 100), c.U(95, 115)],
        }
        rest = {
            "arm_dir": dir_flex_abd(c.U(-10, 20), c.U(5, 25)),
            "arm_twist": c.U(-20, 20),
            "elbow": c.U(5, 40),
        }
        for key in ("arm_dir", "arm_twist", "elbow"):
            a, b = across[key]
            sel = one.view(-1, *([1] * (a.ndim - 1)))
            _side(p, key, a, torch.where(sel, rest[key], b), lead_left)
        return p
