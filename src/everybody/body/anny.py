"""Anny adapter (the default body model, embedded in the ``anny`` wheel).

Frame and pose
--------------
* Anny's frame: Z up, metres, the body faces -Y, the subject's left is +X.
* ``pose`` (B, 22, 3): axis-angle of the 22 body joints ``ANNY_BODY_JOINTS`` (root
  first), in Anny's ``local-ref`` parameterisation: each joint's rotation is a delta in
  world-aligned axes relative to Anny's reference A-pose (arms about 48 degrees down).
  All other bones (fingers, toes, twist bones, eyes) stay at identity.
* The root (pelvis) joint sits at the origin for every shape; ``pose[:, 0]`` rotates the
  body about it and ``transl`` moves it. So the zero pose gives the reference A-pose
  with the root at the origin: ``rest_vertices - root`` up to the A-pose/rest offset
  (at most about 1.5 cm, at the arms). ``upright_orient`` turns the body upright and
  facing an OpenCV camera (x right, y down, z forward).

Shape
-----
``shape`` (B, 6 [+ L]): Anny's six phenotypes (gender, age, muscle, weight, height,
proportions) in Anny's own units (each in [0, 1] for real people; gender 0 male,
1 female; adults have age about 0.77-0.83), then optional local blendshapes chosen by
name (in [-1, 1]). The model is built with ``extrapolate_phenotypes=True``: inside
[0, 1] it is exactly Anny; outside, each phenotype continues linearly along its
nearest segment, so gradients never vanish at the borders (a clamp would zero them).
Keep estimates inside [0, 1] with the shape prior (``everybody.priors``).

Skinning
--------
Anny's warp kernel (``warp_lbs``) wins on large batches; for small ones (at most
``DENSE_SKINNING_MAX_BATCH`` bodies, e.g. one photo being fitted) its per-call set-up dominates,
and Anny's dense matrix-product skinning (``lbs``, the same weights) is faster per iteration.
The adapter takes the dense one for small batches with gradients (fitting iterations) and the
kernel otherwise, so data generation and evaluation (no gradients) are unchanged; the two agree
to float rounding (about 1e-6 m).
"""

from __future__ import annotations

import copy
import os
import threading
import warnings
from pathlib import Path

import numpy as np
import roma
import torch

from everybody.body.anny_lean import LeanAnny, supports
from everybody.body.base import BodyModel, BodyOutput, check_inputs
from everybody.body.parts import NUM_PARTS, bone_to_part
from everybody.body.surface import fit_normal_offsets, inflate

ANNY_BODY_JOINTS: tuple[str, ...] = (
    "root", "spine05", "spine04", "spine03", "spine02", "spine01", "neck01", "head",
    "clavicle.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R", "wrist.R",
    "upperleg01.L", "lowerleg01.L", "foot.L",
    "upperleg01.R", "lowerleg01.R", "foot.R",
)  # fmt: skip
PHENOTYPES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
FULL_TOPOLOGY = "anny"
COARSE_TOPOLOGY = "notoes_collapse10pc"
# Mean adult body: neutral gender, young adult, average muscle/weight/height/proportions.
MEAN_PHENOTYPE: tuple[float, ...] = (0.5, 0.8, 0.5, 0.5, 0.5, 0.5)
# Rotation (axis-angle) from Anny's frame (Z up, facing -Y) to an upright body facing an
# OpenCV camera: X -> X, Y -> Z, Z -> -Y (a quarter turn about X).
UPRIGHT_ORIENT: tuple[float, float, float] = (np.pi / 2, 0.0, 0.0)

_LOCK = threading.RLock()
_ANNY_CACHE: dict[tuple, torch.nn.Module] = {}
# Batches up to this size use Anny's dense skinning, larger ones its warp kernel (see "Skinning").
DENSE_SKINNING_MAX_BATCH = 4


def cache_dir() -> Path:
    """Where the project keeps its derived data (fitted regressors): $EVERYBODY_CACHE or ~/.cache/everybody."""
    p = Path(os.environ.get("EVERYBODY_CACHE", Path.home() / ".cache" / "everybody"))
    p.mkdir(parents=True, exist_ok=True)
    return p


def _quiet_warp() -> None:
    """Keep warp's start-up banner off stdout (commands print JSON there)."""
    try:
        import warp

        warp.config.log_level = warp.LOG_WARNING
    except ImportError:
        pass


def _raw_anny(
    topology: str,
    local_changes: tuple[str, ...],
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
) -> torch.nn.Module:
    """One shared ``anny.Anny`` per (topology, local changes, dtype, device), built once per process.

    The float32 CPU instance is built from Anny's cache; other dtypes/devices are copies of it.
    """
    key = (topology, local_changes, dtype, str(torch.device(device)))
    base_key = (topology, local_changes, torch.float32, "cpu")
    with _LOCK:
        if base_key not in _ANNY_CACHE:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _quiet_warp()
                import anny

                model = anny.Anny(
                    topology=topology,
                    local_changes=list(local_changes) if local_changes else "none",
                    extrapolate_phenotypes=True,
                    pose_parameterization="local-ref",
                )
            _ANNY_CACHE[base_key] = _with_both_skinnings(model.to(torch.float32).eval().requires_grad_(False))
        if key not in _ANNY_CACHE:
            moved = copy.deepcopy(_ANNY_CACHE[base_key]).to(device=device, dtype=dtype)
            moved.faces = moved.faces.to(device)  # not a registered buffer in Anny
            _ANNY_CACHE[key] = moved
        return _ANNY_CACHE[key]


def _with_both_skinnings(model: torch.nn.Module) -> torch.nn.Module:
    """Give ``model`` both of Anny's skinning functions (``_skin_dense``, ``_skin_kernel``); the
    dense one's weights become a buffer, so copies to other devices carry them."""
    kernel = model._skinning_method  # Anny's default: its warp kernel
    model.set_skinning_method("lbs")  # builds the dense (N, bones) weights buffer
    model._skin_dense, model._skin_kernel = model._skinning_method, kernel
    model._skinning_method = kernel
    return model


def anny_version() -> str:
    import importlib.metadata

    return importlib.metadata.version("anny")


class AnnyBody(BodyModel):
    """Anny behind the :class:`BodyModel` interface (see the module docstring for conventions)."""

    def __init__(self, topology: str = FULL_TOPOLOGY, local_changes: tuple[str, ...] = ()) -> None:
        super().__init__()
        self.topology = topology
        self.local_changes = tuple(local_changes)
        raw = _raw_anny(topology, self.local_changes)
        self._raw = [raw]  # kept out of the module tree: shared, moved with .to() below
        missing = [n for n in self.local_changes if n not in raw.local_change_labels]
        if missing:
            raise ValueError(f"local_changes: unknown Anny local blendshapes {missing}")
        self.joint_names = list(ANNY_BODY_JOINTS)
        self.shape_names = list(PHENOTYPES) + list(self.local_changes)
        self.id = f"anny-{anny_version()}/{topology}"
        self.register_buffer("joint_index", torch.tensor([raw.bone_labels.index(n) for n in ANNY_BODY_JOINTS]))
        self.num_bones = len(raw.bone_labels)
        self.register_buffer("faces", raw.faces.detach().clone().long())
        vparts = vertex_parts_from_skinning(raw)
        self.register_buffer("vertex_parts", vparts)
        self.register_buffer("face_parts", face_parts_from_vertices(self.faces, vparts))
        self.register_buffer("upright", torch.tensor(UPRIGHT_ORIENT, dtype=torch.float32))
        self.register_buffer("coco_regressor", self._coco_weights(raw))
        nv = raw.template_vertices.shape[0]
        offsets = fitted_surface_offsets(topology, self.local_changes, num_vertices=nv) if "collapse" in topology else None
        self.register_buffer("surface_offsets", offsets)
        # the fit's hot path (``body.anny_lean``); False: Anny's own forward, the reference
        self.lean = LeanAnny(raw) if supports(raw) else None
        self.lean_forward = self.lean is not None

    # -- construction helpers -------------------------------------------------------------
    def _coco_weights(self, raw: torch.nn.Module) -> torch.Tensor:
        """(17, N) linear COCO-17 regressor: Anny's own on native topologies, fitted otherwise."""
        if "collapse" not in self.topology:
            import anny

            kp = anny.KeypointsRegressor.coco(raw)
            w = torch.zeros(kp.regression_weights.shape[0], raw.template_vertices.shape[0])
            if getattr(kp, "is_sparse", False):
                w.scatter_(1, kp.regression_indices.long(), kp.regression_weights.float())
            else:
                w = kp.regression_weights.float()
            return w[:17].contiguous()
        return fitted_coco_regressor(self.topology, self.local_changes, num_vertices=raw.template_vertices.shape[0])

    # -- public API -----------------------------------------------------------------------
    @property
    def raw(self) -> torch.nn.Module:
        """The underlying ``anny.Anny`` module (shared; float32)."""
        return self._raw[0]

    @property
    def upright_orient(self) -> torch.Tensor:
        """(3,) axis-angle: Anny frame -> upright body facing an OpenCV camera."""
        return self.upright

    def _apply(self, fn, recurse=True):  # follow the buffers' device/dtype with a private Anny copy
        out = super()._apply(fn, recurse)
        ref = self.coco_regressor
        self._raw[0] = _raw_anny(self.topology, self.local_changes, ref.dtype, ref.device)
        return out

    def render_vertices(self, vertices: torch.Tensor) -> torch.Tensor:
        """Posed vertices to rasterise: decimated topologies are moved along their normals by
        offsets fitted to the full surface (``fitted_surface_offsets``), the full one as is."""
        if self.surface_offsets is None:
            return vertices
        return inflate(vertices, self.faces, self.surface_offsets)

    def mean_shape(self, batch_size: int = 1) -> torch.Tensor:
        s = torch.zeros(batch_size, self.num_shape, dtype=self.coco_regressor.dtype, device=self.coco_regressor.device)
        s[:, : len(PHENOTYPES)] = torch.tensor(MEAN_PHENOTYPE, dtype=s.dtype, device=s.device)
        return s

    def zero_pose(self, batch_size: int = 1) -> torch.Tensor:
        return torch.zeros(batch_size, self.num_joints, 3, dtype=self.coco_regressor.dtype, device=self.coco_regressor.device)

    def _split_shape(self, shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        pheno = shape[:, : len(PHENOTYPES)]
        local = shape[:, len(PHENOTYPES):] if self.local_changes else None
        return pheno, local

    def bone_transforms(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, 22, 3) axis-angle -> (B, num_bones, 4, 4) deltas, identity for the other bones."""
        b = pose.shape[0]
        rot = roma.rotvec_to_rotmat(pose)
        deltas = torch.eye(4, dtype=pose.dtype, device=pose.device).repeat(b, self.num_bones, 1, 1)
        idx = self.joint_index
        top = deltas[:, :, :3, :3].index_copy(1, idx, rot)
        deltas = torch.cat([torch.cat([top, deltas[:, :, :3, 3:]], -1), deltas[:, :, 3:]], -2)
        return deltas

    def forward(
        self, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None = None, rotmat: torch.Tensor | None = None
    ) -> BodyOutput:
        """Posed mesh, COCO-17 joints and rest mesh; see the module docstring for frames and units.
        ``rotmat``: ``pose``'s rotation matrices (B, 22, 3, 3) when known (``BodyModel.forward``)."""
        check_inputs(self, pose, shape, transl)
        pheno, local = self._split_shape(shape)
        raw = self.raw
        lean = self.lean if self.lean_forward else None
        if lean is not None:
            rot = rotmat if rotmat is not None else roma.rotvec_to_rotmat(pose)
            eye = torch.eye(3, dtype=rot.dtype, device=rot.device).expand(pose.shape[0], self.num_bones, 3, 3)
            rest_verts, heads, R = lean.rest(lean.coefficients(pheno))
            transforms = lean.transforms(eye.index_copy(1, self.joint_index, rot), R, heads)
        with _LOCK:  # the shared module's skinning function is chosen per call
            dense = pose.shape[0] <= DENSE_SKINNING_MAX_BATCH and torch.is_grad_enabled()
            raw._skinning_method = raw._skin_dense if dense else raw._skin_kernel
            if lean is not None:
                out = {"vertices": raw.get_skinned_vertices(rest_verts, transforms), "rest_vertices": rest_verts}
            else:
                out = raw(self.bone_transforms(pose), phenotype_kwargs=pheno, local_changes_kwargs=local)
        verts = out["vertices"]
        if transl is not None:
            verts = verts + transl[:, None, :]
        joints = torch.einsum("kn,bnc->bkc", self.coco_regressor, verts)
        rest = out["rest_vertices"].expand(verts.shape[0], -1, -1)
        return BodyOutput(vertices=verts, joints=joints, rest_vertices=rest)

    def rest_vertices(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) rest-pose mesh for ``shape`` without skinning (cheap)."""
        pheno, local = self._split_shape(shape)
        return _raw_rest_vertices(self.raw, pheno, local)

    def full(self) -> AnnyBody:
        """The same model on the full-resolution ``anny`` topology (shares the Anny data)."""
        if self.topology == FULL_TOPOLOGY:
            return self
        ref = self.coco_regressor
        return load_anny(topology=FULL_TOPOLOGY, local_changes=self.local_changes, dtype=ref.dtype, device=ref.device)

    def anthropometry(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Height (m), waist circumference (m), mass (kg) and BMI of each body, on the full mesh."""
        full = self.full()
        import anny

        rest = full.rest_vertices(shape)
        a = anny.Anthropometry(full.raw)(rest)
        return {"height_m": a["height"], "waist_m": a["waist_circumference"], "mass_kg": a["mass"], "bmi": a["bmi"]}

    def params_to_json(self, pose: torch.Tensor, shape: torch.Tensor, transl: torch.Tensor | None = None) -> dict:
        d = super().params_to_json(pose, shape, transl)
        d["pose_parameterization"] = "anny local-ref, root at origin"
        return d


_MODEL_CACHE: dict[tuple, AnnyBody] = {}


def load_anny(
    topology: str = FULL_TOPOLOGY,
    local_changes: tuple[str, ...] | list[str] = (),
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
) -> AnnyBody:
    """The Anny adapter on ``topology`` ("anny" full mesh, or e.g. "notoes_collapse10pc").

    Adapters are cached per (topology, local changes, dtype, device) within a process.
    """
    key = (topology, tuple(local_changes), dtype, str(device))
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = AnnyBody(topology=topology, local_changes=tuple(local_changes)).to(device=device, dtype=dtype)
    return _MODEL_CACHE[key]


def vertex_parts_from_skinning(raw: torch.nn.Module) -> torch.Tensor:
    """(N,) part id per vertex: sum of the vertex's skinning weights per part, argmax."""
    part_of_bone = torch.tensor([bone_to_part(b) for b in raw.bone_labels])
    w = raw.vertex_bone_weights.detach().float()
    idx = raw.vertex_bone_indices.detach().long()
    per_part = torch.zeros(w.shape[0], NUM_PARTS).scatter_add_(1, part_of_bone[idx], w)
    return per_part.argmax(1)


def face_parts_from_vertices(faces: torch.Tensor, vertex_parts: torch.Tensor) -> torch.Tensor:
    """(F,) part id per face: the majority part of its three vertices (ties -> smallest id)."""
    return torch.mode(vertex_parts[faces], dim=1).values


class CacheWarning(UserWarning):
    """A cache file was unreadable or failed validation and is being rebuilt."""


def load_cache_array(path: Path, check) -> np.ndarray | None:
    """A cached ``.npy`` array, or None when absent; a file that cannot be read without pickle or
    that ``check`` (array -> None or the problem) rejects is deleted with a ``CacheWarning``
    naming it, so the caller rebuilds it."""
    import warnings

    if not path.exists():
        return None
    try:
        arr = np.load(path, allow_pickle=False)
        problem = check(arr) if isinstance(arr, np.ndarray) else f"not an array ({type(arr).__name__})"
    except Exception as e:  # noqa: BLE001 - truncated, foreign or pickled content
        problem = f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
    if problem is None:
        return arr
    warnings.warn(f"{path}: corrupt cache file ({problem}); rebuilding it", CacheWarning, stacklevel=3)
    path.unlink(missing_ok=True)
    return None


def _check_float(arr: np.ndarray, ndim: int, first: int | None, size: int | None, limit: float) -> str | None:
    if arr.dtype.kind != "f":
        return f"dtype {arr.dtype}, expected float"
    if arr.ndim != ndim or (first is not None and arr.shape[0] != first) or (size is not None and arr.shape[-1] != size):
        return f"shape {arr.shape}"
    if not np.isfinite(arr).all():
        return "NaN or inf values"
    if arr.size and float(np.abs(arr).max()) > limit:
        return f"values up to {float(np.abs(arr).max()):.3g} (expected <= {limit:g})"
    return None


def _check_regressor(arr: np.ndarray, num_vertices: int | None) -> str | None:
    bad = _check_float(arr, 2, 17, num_vertices, 100.0)
    if bad is None and not np.allclose(arr.sum(1), 1.0, atol=0.05):
        return "rows do not sum to one"
    return bad


def _save_cache(path: Path, arr: np.ndarray) -> None:
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npy", dir=path.parent)
    os.close(fd)
    try:
        np.save(tmp, arr)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def fitted_coco_regressor(topology: str, local_changes: tuple[str, ...] = (), n_samples: int = 192,
                          num_vertices: int | None = None) -> torch.Tensor:  # fmt: skip
    """(17, N) COCO-17 regressor for a topology Anny has none for, fitted to the full mesh's.

    Bodies with random phenotypes and poses are generated on both topologies; for each
    keypoint, weights over its 32 nearest coarse vertices (summing to one) are solved by
    least squares against the full mesh's COCO keypoints. Cached in ``cache_dir()`` (validated
    on load: (17, ``num_vertices``) finite rows summing to one, else rebuilt with a warning).
    """
    path = cache_dir() / f"coco_regressor_{anny_version()}_{topology}.npy"
    cached = load_cache_array(path, lambda a: _check_regressor(a, num_vertices))
    if cached is not None:
        return torch.from_numpy(cached.astype(np.float32))
    full = AnnyBody(FULL_TOPOLOGY, local_changes)
    coarse_raw = _raw_anny(topology, tuple(local_changes))
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(n_samples, len(ANNY_BODY_JOINTS), 3, generator=g) * 0.35
    pose[:, 0] = 0.0
    shape = torch.rand(n_samples, full.num_shape, generator=g)
    with torch.no_grad():
        target = full(pose, shape).joints  # (S, 17, 3)
        cverts = coarse_raw(full.bone_transforms(pose), phenotype_kwargs=shape[:, :6])["vertices"]  # (S, M, 3)
    m = cverts.shape[1]
    weights = torch.zeros(17, m, dtype=torch.float64)
    mean_v = cverts.mean(0)
    mean_t = target.mean(0)
    for k in range(17):  # 17 tiny solves at build time only
        nn_idx = torch.cdist(mean_t[k : k + 1], mean_v)[0].topk(32, largest=False).indices
        a = cverts[:, nn_idx, :].permute(0, 2, 1).reshape(-1, 32).double()  # (S*3, 32)
        y = target[:, k, :].reshape(-1).double()
        lam = 1e3  # sum-to-one constraint as a heavy extra row, small ridge for stability
        a_aug = torch.cat([a, lam * torch.ones(1, 32, dtype=torch.float64), 1e-3 * torch.eye(32, dtype=torch.float64)])
        y_aug = torch.cat([y, torch.tensor([lam], dtype=torch.float64), torch.zeros(32, dtype=torch.float64)])
        sol = torch.linalg.lstsq(a_aug, y_aug[:, None]).solution[:, 0]
        weights[k, nn_idx] = sol
    w = weights.float()
    _save_cache(path, w.numpy())
    return w


def _raw_rest_vertices(raw: torch.nn.Module, pheno: torch.Tensor, local: torch.Tensor | None) -> torch.Tensor:
    """(B, N, 3) rest-pose mesh of an ``anny.Anny`` module without skinning."""
    _, p, lc, fa = raw.get_tensor_inputs(None, pheno, local, None)
    return raw.get_rest_vertices(raw._get_phenotype_blendshape_coefficients(p, lc, fa))


def fitted_surface_offsets(topology: str, local_changes: tuple[str, ...] = (), n_samples: int = 16,
                           num_vertices: int | None = None) -> torch.Tensor:  # fmt: skip
    """(N,) metres along the vertex normals that put a decimated topology on the full surface.

    ``everybody.body.surface.fit_normal_offsets`` in the rest pose of ``n_samples`` random
    phenotypes (local blendshapes at 0), averaged. Without it the decimated mesh's
    silhouettes are about 1.5 % smaller than the full mesh's. Cached in ``cache_dir()`` (validated
    on load: (``num_vertices``,) finite offsets below 0.1 m, else rebuilt with a warning).
    """
    path = cache_dir() / f"surface_offsets_{anny_version()}_{topology}.npy"
    cached = load_cache_array(path, lambda a: _check_float(a, 1, None, num_vertices, 0.1))
    if cached is not None:
        return torch.from_numpy(cached.astype(np.float32))
    full = AnnyBody(FULL_TOPOLOGY, local_changes)
    coarse_raw = _raw_anny(topology, tuple(local_changes))
    faces = coarse_raw.faces.detach().long()
    g = torch.Generator().manual_seed(0)
    shape = torch.zeros(n_samples, full.num_shape)
    shape[:, : len(PHENOTYPES)] = torch.rand(n_samples, len(PHENOTYPES), generator=g)
    with torch.no_grad():
        rest_full = full.rest_vertices(shape)
        rest_coarse = _raw_rest_vertices(coarse_raw, shape[:, : len(PHENOTYPES)], None)
        offsets = torch.stack([fit_normal_offsets(rest_coarse[i], faces, rest_full[i]) for i in range(n_samples)]).mean(0)
    _save_cache(path, offsets.float().numpy())
    return offsets.float()
