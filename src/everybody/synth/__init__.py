"""The synthetic world: Anny bodies rendered into datasets in the FORMAT.md layout.

>>> from everybody.synth import SynthConfig, generate
>>> summary = generate("data/obese", split="obese", n=256, seed=1, config=SynthConfig())

Splits (``SPLITS``)
-------------------
* ``train``: adults with BMI <= ``bmi_train_max`` (27), the biased training distribution.
* ``standard``: the same distribution as ``train`` from disjoint random streams (a test split).
* ``obese``: adults with BMI >= ``bmi_obese_min`` (30) only (a test split).
* ``pool``: the whole adult population (all BMIs; about 16 % >= 30 with the default shape
  distribution), written without ``gt/``: the 2D-only data for pseudo-labelling.

Bodies come from ``shapes`` (Anny's calibrated sampler for gender, age, height, proportions;
Beta weight/muscle; rejection sampling on BMI), poses from ``poses`` (families, limits,
self-intersection rejection, random yaw and mild pitch/roll).

Modules
-------
``config`` (``SynthConfig``, ``WideConfig``, split names), ``streams`` (per-item random
streams), ``shapes``, ``poses`` / ``poses_wide`` / ``pose_geometry`` (bodies and poses),
``placement`` (camera), ``visibility`` (keypoint visibility), ``noise`` (annotation noise),
``shading`` and ``occluders`` (images), ``world`` (one chunk of items), ``driver`` (``generate``:
the loop and the files), ``random_bodies`` (a quick image-free dataset for smoke tests). The
rasteriser is ``everybody.render.front`` (``"fast"``) or ``everybody.render.rasterize``.

Camera and placement
--------------------
Perspective, OpenCV frame, camera at the origin, R = I: the gt ``vertices`` / ``joints3d`` are the
body model's output with the chosen ``transl``. Focal length f ~ U(``focal_range``) x
``image_size`` / 256 (fx = fy, principal point at the image centre). The body is placed (depth
and lateral offset, a few fixed-point iterations on the exact projection) so that its tight
projected box, grown by a detector-like margin m ~ U(``box_margin_range``), spans a fraction
U(``fill_range``) of the image along its longer side, at a random position inside the image.

Per item (stem ``{split}_{index:06d}``)
---------------------------------------
* ``masks/<stem>.png``: six-part labels (0 background, 1 head, 2 torso, 3/4 left/right arm, 5/6
  left/right leg) of the nearest surface at each pixel centre (z-buffer), plus boundary noise.
  ``rasterizer="fast"`` (default) uses ``everybody.render.front.rasterize_front`` (float32,
  front faces), ``"exact"`` ``everybody.render.rasterize``; both follow the same rules and
  agree pixel for pixel in the tests.
* ``images/<stem>.png``: Lambertian RGB (``shading``) from the same rasterisation.
* ``annotations.json``: COCO-17 keypoints (x, y, v) in pixels, bbox = tight box of the written
  mask, camera K.
* ``gt/<stem>.npz`` (not for ``pool``): FORMAT.md schema (full-resolution topology), anthropometry
  JSON, and the extension key ``keypoints2d_clean`` (17, 3) float32: the exact projected
  keypoints with their clean visibility (x, y kept even where v = 0 because out of the image).
  ``params`` JSON holds Anny's pose/shape/transl (``pose[0]``, the root, is the global rotation
  in the camera frame: view x upright x pelvis tilt), ``K``, and ``synth`` metadata (split,
  index, pose family, view angles, pose rounds).

Keypoint visibility (clean)
---------------------------
v = 0 outside the image, v = 1 behind another body part or deep behind its own part (ray
casting of the posed mesh), else v = 2: the rule is in ``visibility``.

Annotation noise (``noise``; not applied with ``clean=True``; defaults are mild)
-----------------------------------------------------------------------------
* keypoints: Gaussian jitter of std ``kp_jitter`` x max(box w, h) (default 1 %), each labelled
  keypoint dropped (v -> 0) with probability ``kp_drop`` (3 %); jittered points leaving the image
  get v = 0.
* masks: in random ``mask_noise_block``-pixel blocks (probability ``mask_noise_prob``), part
  boundaries move by ``mask_noise`` pixels (grey dilation by max-pooling the label map, or
  erosion by min-pooling, chosen per block).

Wide world (``poses="wide"``, ``WideConfig``)
-------------------------------------------
The same bodies, splits, rendering, visibility rule and noise, with a broader pose, view and
camera distribution (``everybody synth --poses wide``):

* poses from ``poses_wide`` (fifteen families: today's five plus running, kicking, lunge,
  throwing, dance, sitting on the ground, crouching, kneeling, arms overhead, arms crossed;
  wider limits; more self-intersection queries and Anny's mesh-collision check);
* view: yaw over the full circle (back to the camera included), pitch up to +-45 and roll up to
  +-30 degrees (uniform);
* camera: focal length log-uniform in 160..1000 px at 256 px (short focal lengths put the
  camera close, so near limbs are strongly foreshortened); every vertex at least
  ``min_depth_m`` (0.5 m) in front of the camera;
* framing (``FRAMINGS``, probabilities ``framing_probs`` 0.6 / 0.2 / 0.2): "full" places the
  whole body as in the standard world; "knees" and "waist" place only the vertices above the
  knees / the waist (head, chest, shoulders, upper arms) so that the frame cuts the body there
  and the rest leaves the image. Truncated keypoints get v = 0 (the existing rule: outside the
  image), the mask is cut at the image border, and ``bbox`` is the box of the visible mask;
* occluders (``occluders``): 0-2 flat shapes pasted over the image. Occluded pixels are
  background in the mask, covered visible keypoints become v = 1 (labelled, not visible),
  ``gt/<stem>.npz`` has the extension ``occluder_mask`` (H, W) uint8;
* ``params.synth`` also records ``poses``, ``framing`` and ``occluders`` (count); the ground
  truth (3D, ``keypoints2d_clean`` positions) stays exact.

``synth.json`` of a standard dataset is unchanged (no ``poses`` / ``wide`` keys), and so is
every standard file: ``poses="standard"`` draws exactly the same random streams as before.
The wide world draws its own layout (512 pose uniforms per round, 6 camera uniforms, then the
occluder uniforms), so wide datasets are reproducible in the same way.

Reproducibility and resuming
----------------------------
Item i draws all of its random numbers from its own ``torch.Generator`` seeded from
blake2b(seed, split, i), so streams of different splits never overlap and the random parameters
of an item do not depend on n. Items are computed in fixed chunks of ``batch_size``
([k * batch_size, (k + 1) * batch_size), always the whole chunk, so floating-point batching is
identical between runs); the same arguments give byte-identical files (with the same torch
build; ``num_threads`` fixes the thread count, which changes float rounding). The noise streams are drawn whether or not ``clean`` is set, so a clean and a noisy run
with the same seed hold the same bodies, cameras and images. Every file is written atomically and annotations.json is rewritten after each chunk;
a rerun into the same directory skips items already recorded, so an interrupted run resumes
where it stopped and produces the same files as an uninterrupted one. ``synth.json`` in the
dataset root records split, seed and config; a rerun with different ones raises ValueError.
"""

from __future__ import annotations

from everybody.synth.config import FRAMINGS, POSE_DISTRIBUTIONS, SPLITS, SynthConfig, WideConfig
from everybody.synth.driver import generate
from everybody.synth.streams import item_seed

__all__ = ["SPLITS", "POSE_DISTRIBUTIONS", "FRAMINGS", "SynthConfig", "WideConfig", "generate", "item_seed"]
