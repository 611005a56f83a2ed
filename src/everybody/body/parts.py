"""The six body parts of the paper's shape loss (LSP convention).

Part ids used on meshes (``vertex_parts``, ``face_parts``) are 0..5; label maps
(masks on disk, renderer output) use ``part id + 1`` with 0 for background.
"Left" is the subject's left. Hands belong to the arms, feet to the legs and
the neck to the head.

Label values of a uint8 label map (FORMAT.md): ``BACKGROUND`` (0), parts 1..``NUM_PARTS``,
``SILHOUETTE`` (255: the foreground of a silhouette mask, part unknown) and ``UNKNOWN`` (254:
internal only, e.g. crop pixels outside the image; never written to disk).
"""

from __future__ import annotations

PART_NAMES: tuple[str, ...] = ("head", "torso", "left_arm", "right_arm", "left_leg", "right_leg")
NUM_PARTS = 6
BACKGROUND = 0
SILHOUETTE = 255
UNKNOWN = 254

# Groups used by per-part PVE-T (FORMAT.md): part ids in each group.
PART_GROUPS: dict[str, tuple[int, ...]] = {
    "torso": (1,),
    "legs": (4, 5),
    "arms": (2, 3),
    "head": (0,),
}

# Label swap under a left/right image flip (labels 0..6, background kept).
FLIP_LABELS: tuple[int, ...] = (0, 1, 2, 4, 3, 6, 5)


def bone_to_part(bone: str) -> int:
    """Part id (0..5) of a skeleton bone, by name (Anny/MakeHuman naming: '.L'/'.R' suffix).

    head/neck02/neck03/jaw/eye/tongue -> head; upperarm/lowerarm/wrist/finger/
    metacarpal/shoulder01 -> arm of its side; upperleg/lowerleg/foot/toe -> leg
    of its side; everything else -> torso.
    """
    name = bone.lower()
    side_left = name.endswith(".l") or name.endswith("_l") or ".l." in name
    if any(k in name for k in ("head", "neck02", "neck03", "jaw", "eye", "tongue", "teeth")):
        return 0
    if any(k in name for k in ("upperarm", "lowerarm", "wrist", "finger", "metacarpal", "shoulder01", "thumb")):
        return 2 if side_left else 3
    if any(k in name for k in ("upperleg", "lowerleg", "foot", "toe")):
        return 4 if side_left else 5
    return 1
