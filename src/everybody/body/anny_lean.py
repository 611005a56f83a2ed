"""Anny's forward in few, batched tensor operations (the fit's hot path; the reference is ``anny``).

A fit evaluates the body model 180 times per image (OMR 5P4Q), at batch 1 for one photo. There
the cost is the number of tensor operations, not their size: Anny's general forward takes about
700 operations forward (1450 with the backward pass) for one body. ``LeanAnny`` computes the same
function of (joint rotations, phenotypes) for the configuration the adapter builds (cached bone
orientations, ``local-ref`` poses, rotation-only deltas, no local changes) in about 300 (710):

* phenotype blendshape coefficients: the piecewise-linear weights of every phenotype at once
  (one ``searchsorted`` over a padded anchor table) instead of one interpolation per phenotype;
* rest mesh, bone heads and the bones' orientation matrices: one matrix product each;
* the rest orientations, the rotations nearest to those matrices (what Anny's
  ``roma.special_procrustes`` gives): Horn's quaternion method as one symmetric 4x4
  eigenproblem per bone (``nearest_rotation``), with the top eigenvector's closed-form gradient;
* forward kinematics by pointer doubling: each bone's chain of 4x4 transforms is composed in
  ceil(log2(depth)) = 5 batched products over all bones, instead of one per depth level (17).

Skinning stays Anny's (``AnnyBody.forward`` picks the dense product or the warp kernel). Tests
compare every output and the gradients with ``anny.Anny.forward`` (``tests/test_anny_lean.py``).
Frames and units are Anny's (metres, Z up); the adapter's docstring has the conventions.
"""

from __future__ import annotations

import torch
from torch import Tensor


def supports(raw: torch.nn.Module) -> bool:
    """Whether ``LeanAnny`` reproduces ``raw``'s forward: cached bone orientations, ``local-ref``
    poses, no rest-orientation refiner, no local changes or facial actions, and the races left
    at Anny's default (the adapter's configuration); other models keep Anny's own forward."""
    races = {"african", "asian", "caucasian"}
    return (
        getattr(raw, "bone_orientation", None) == "cached"
        and getattr(raw, "pose_parameterization", None) == "local-ref"
        and getattr(raw, "rest_orientation_refiner", None) is None
        and hasattr(raw, "stacked_phenotype_blend_shapes_mask")
        and not list(getattr(raw, "local_change_labels", [None]))
        and not list(getattr(raw, "facial_action_labels", [None]))
        and not races & set(getattr(raw, "phenotype_labels", []))
    )


def _variations() -> dict[str, list[str]]:
    from anny.models.model_data import PHENOTYPE_VARIATIONS

    return {k: list(v) for k, v in PHENOTYPE_VARIATIONS.items()}


class LeanAnny(torch.nn.Module):
    """``raw``'s forward up to skinning: ``coefficients``, ``rest`` and ``transforms`` (shapes below).

    Built from an ``anny.Anny`` for which ``supports(raw)``; its constant tensors are buffers, so
    ``.to()`` moves them with the adapter. Phenotypes ``raw`` does not expose (cup size, firmness,
    the races) stay at Anny's default 0.5, as in ``raw.forward``.
    """

    def __init__(self, raw: torch.nn.Module) -> None:
        super().__init__()
        if not supports(raw):
            raise ValueError("LeanAnny: needs Anny with cached bone orientations and local-ref poses")
        from anny.utils.interpolation import linear_interpolation_coefficients

        dtype = raw.template_vertices.dtype
        labels = list(raw.phenotype_labels)
        variations = _variations()
        self.extrapolate = bool(raw.extrapolate_phenotypes)
        # Interpolated phenotypes given as inputs (dynamic) and fixed at 0.5 (constant weights).
        dyn = [f for f in variations if f != "race" and f in labels]
        n_max = max(len(variations[f]) for f in dyn) if dyn else 1
        table = torch.full((max(len(dyn), 1), n_max), float("inf"), dtype=dtype)
        for i, f in enumerate(dyn):
            a = raw.anchors[f].detach().to(dtype)
            table[i, : a.numel()] = a
        self.register_buffer("anchor_table", table, persistent=False)  # (F, n_max), +inf padded
        self.register_buffer("anchor_last", torch.tensor([len(variations[f]) - 1 for f in dyn] or [1]), persistent=False)
        self.register_buffer("dyn_labels", torch.tensor([labels.index(f) for f in dyn], dtype=torch.long), persistent=False)
        # Columns: [dynamic weights (F x n_max, flattened) | constants]; ``perm`` puts them in Anny's
        # order of variations (PHENOTYPE_VARIATIONS flattened). Races at 0.5 each weigh 1/3.
        const_vals: list[float] = []
        column: dict[str, int] = {}
        const_base = len(dyn) * n_max
        half = torch.full((1,), 0.5, dtype=dtype)
        for f, keys in variations.items():
            if f == "race":
                for key in keys:
                    column[key] = const_base + len(const_vals)
                    const_vals.append(1.0 / 3.0)
            elif f in dyn:
                for j, key in enumerate(keys):
                    column[key] = dyn.index(f) * n_max + j
            else:
                w = linear_interpolation_coefficients(half, raw.anchors[f].to(dtype), extrapolate=self.extrapolate)[0]
                for j, key in enumerate(keys):
                    column[key] = const_base + len(const_vals)
                    const_vals.append(float(w[j]))
        order = [column[key] for keys in variations.values() for key in keys]
        self.register_buffer("perm", torch.tensor(order, dtype=torch.long), persistent=False)
        self._const_vals = tuple(const_vals)  # exact values, made per dtype (``_constants``)
        self._const: dict[tuple, Tensor] = {}
        mask = raw.stacked_phenotype_blend_shapes_mask.detach().to(dtype)
        self.register_buffer("mask", mask, persistent=False)  # (K, V)
        self.register_buffer("mask_off", 1.0 - mask, persistent=False)
        proj = raw.phenotype_blendshape_projection
        self.register_buffer("projection", None if proj is None else proj.detach().to(dtype), persistent=False)
        # Rest model: flattened blendshapes (views of Anny's buffers, no copies).
        C = raw.blendshapes.shape[0]
        self.register_buffer("template", raw.template_vertices.detach(), persistent=False)
        self.register_buffer("blend", raw.blendshapes.detach().reshape(C, -1), persistent=False)
        self.register_buffer("heads0", raw.template_bone_heads.detach(), persistent=False)
        self.register_buffer("heads_blend", raw.bone_heads_blendshapes.detach().reshape(C, -1), persistent=False)
        self.register_buffer("orient0", raw.bone_template_orientation_matrices.detach(), persistent=False)
        self.register_buffer("orient_blend", raw.bone_orientation_blendshapes.detach().reshape(C, -1), persistent=False)
        self.root_identity = bool(raw.root_identity_orientation)
        # Kinematics: parent per bone (root: itself), reference orientations U (None: the rest ones).
        parent = raw.kinematic_chain_indices[3].detach().long().clone()
        self.register_buffer("parent", parent, persistent=False)
        ref = raw.reference_bone_orientations
        self.register_buffer("reference", None if ref is None else ref.detach().to(dtype), persistent=False)
        self.register_buffer("ancestors", _doubling_tables(parent), persistent=False)  # (steps, nb + 1)

    # -- phenotypes -> blendshape coefficients ------------------------------------------------
    def coefficients(self, pheno: Tensor) -> Tensor:
        """(B, P) phenotypes (``raw.phenotype_labels`` order) -> (B, C) blendshape coefficients, as
        ``raw._get_phenotype_blendshape_coefficients``."""
        B = pheno.shape[0]
        parts = []
        if self.dyn_labels.numel():
            v = pheno.index_select(1, self.dyn_labels).t()  # (F, B)
            table = self.anchor_table
            if not self.extrapolate:
                lo, hi = table[:, :1], table.gather(1, self.anchor_last[:, None])
                v = torch.where(v < lo, lo, v)
                v = torch.where(v > hi, hi, v)
            idx = torch.searchsorted(table, v.contiguous(), side="left")
            idx = torch.minimum(idx.clamp_min(1), self.anchor_last[:, None])
            lower, upper = table.gather(1, idx - 1), table.gather(1, idx)
            alpha = (v - lower) / (upper - lower)  # (F, B)
            slots = torch.arange(table.shape[1], device=v.device)
            w = (1.0 - alpha)[..., None] * (slots == (idx - 1)[..., None]).to(v.dtype)
            w = w + alpha[..., None] * (slots == idx[..., None]).to(v.dtype)  # (F, B, n_max)
            parts.append(w.transpose(0, 1).reshape(B, -1))
        parts.append(self._constants(pheno).expand(B, -1))
        phens = torch.cat(parts, 1).index_select(1, self.perm)  # (B, V) in Anny's order
        wi = torch.prod(phens[:, None, :] * self.mask + self.mask_off, dim=-1)  # (B, K)
        if self.projection is not None:
            wi = wi @ self.projection
        return wi

    def _constants(self, like: Tensor) -> Tensor:
        key = (like.dtype, like.device)
        if key not in self._const:
            self._const[key] = torch.tensor(self._const_vals, dtype=like.dtype, device=like.device)
        return self._const[key]

    # -- coefficients -> rest mesh and bones --------------------------------------------------
    def rest(self, coeffs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, C) coefficients -> rest vertices (B, N, 3), bone heads (B, nb, 3) and rest bone
        orientations (B, nb, 3, 3), as ``raw._get_cached_rest_model``."""
        B = coeffs.shape[0]
        verts = self.template + (coeffs @ self.blend).view(B, *self.template.shape)
        heads = self.heads0 + (coeffs @ self.heads_blend).view(B, *self.heads0.shape)
        M = self.orient0 + (coeffs @ self.orient_blend).view(B, *self.orient0.shape)
        R = nearest_rotation(M)
        if self.root_identity:
            eye = torch.eye(3, dtype=R.dtype, device=R.device).expand(B, 1, 3, 3)
            R = torch.cat([eye, R[:, 1:]], 1)
        return verts, heads, R

    # -- forward kinematics -------------------------------------------------------------------
    def transforms(self, deltas: Tensor, R: Tensor, heads: Tensor) -> Tensor:
        """(B, nb, 3, 3) local-ref delta rotations, rest orientations R and heads h -> (B, nb, 4, 4)
        skinning transforms T_c = W_c P_c^-1 (``anny.utils.kinematics.forward_kinematic``).

        With U the reference orientations and p the parent: K_c = [U_p^T D_c U_c | U_p^T A_p (h_c - h_p)],
        A_p = U_p R_p^T (A_0 = I), the root's W_0 = [U_0^T D_0 U_0 | 0], and W_c = W_p K_c."""
        B, nb = deltas.shape[:2]
        U = self.reference if self.reference is not None else R
        par = self.parent
        h_off = heads - heads[:, par]
        eye3 = torch.eye(3, dtype=R.dtype, device=R.device)
        A = torch.cat([eye3.expand(B, 1, 3, 3), U[..., 1:, :, :] @ R[:, 1:].transpose(-1, -2)], 1)
        q_off = (A[:, par] @ h_off[..., None])[..., 0]  # (B, nb, 3)
        Ut = U.transpose(-1, -2)
        Upt = Ut[..., par, :, :]
        DU = deltas @ U
        Krot = Upt @ DU
        Kt = (Upt @ q_off[..., None])[..., 0]
        # the root: its own reference frame, no offset
        Krot = torch.cat([Ut[..., :1, :, :].expand(B, 1, 3, 3) @ DU[:, :1], Krot[:, 1:]], 1)
        Kt = torch.cat([Kt.new_zeros(B, 1, 3), Kt[:, 1:]], 1)
        X = _homogeneous(Krot, Kt)
        X = torch.cat([X, torch.eye(4, dtype=X.dtype, device=X.device).expand(B, 1, 4, 4)], 1)  # sentinel
        for anc in self.ancestors:  # X_c <- X_{a(c)} X_c, a the ancestor 2^k levels up
            X = X.index_select(1, anc) @ X
        W = X[:, :nb]
        T_rot = W[..., :3, :3] @ R.transpose(-1, -2)
        T_t = W[..., :3, 3] - (T_rot @ heads[..., None])[..., 0]
        return _homogeneous(T_rot, T_t)


def _quaternion_basis() -> Tensor:
    """(9, 16) float64 Q with R(q).flatten() = (q q^T).flatten() @ Q.T for a unit quaternion
    q = (w, x, y, z), so that tr(R(q)^T M) = q^T N q with N = (M.flatten() @ Q).view(4, 4)."""
    w, x, y, z = range(4)
    terms = {  # R_ij = sum of c * q_k * q_l
        (0, 0): [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)], (0, 1): [(2, x, y), (-2, w, z)],
        (0, 2): [(2, x, z), (2, w, y)], (1, 0): [(2, x, y), (2, w, z)],
        (1, 1): [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)], (1, 2): [(2, y, z), (-2, w, x)],
        (2, 0): [(2, x, z), (-2, w, y)], (2, 1): [(2, y, z), (2, w, x)],
        (2, 2): [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    }  # fmt: skip
    Q = torch.zeros(9, 4, 4, dtype=torch.float64)
    for (i, j), cs in terms.items():
        for c, k, m in cs:  # symmetric: half on each side of the diagonal
            Q[3 * i + j, k, m] += c / 2
            Q[3 * i + j, m, k] += c / 2
    return Q.reshape(9, 16)


_QUAT_BASIS = _quaternion_basis()
_GRADIENT_EPS = 1e-5  # as roma's special_procrustes: 1 / t damped to t / (t^2 + eps^2)


class _TopEigenvector(torch.autograd.Function):
    """Unit eigenvector (..., 4) of the largest eigenvalue of symmetric (..., 4, 4) matrices, with
    dq = sum_i v_i v_i^T dN q / (lambda_max - lambda_i) (damped) as its derivative."""

    @staticmethod
    def forward(ctx, N: Tensor) -> Tensor:  # type: ignore[override]
        lam, V = torch.linalg.eigh(N)  # ascending
        ctx.save_for_backward(lam, V)
        return V[..., 3]

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        lam, V = ctx.saved_tensors
        q, rest = V[..., 3], V[..., :3]
        t = lam[..., 3:] - lam[..., :3]
        c = (rest.transpose(-1, -2) @ g[..., None])[..., 0] * (t / (t * t + _GRADIENT_EPS**2))  # (..., 3)
        w = (rest @ c[..., None])[..., 0]
        G = w[..., :, None] * q[..., None, :]
        return 0.5 * (G + G.transpose(-1, -2))


def nearest_rotation(M: Tensor) -> Tensor:
    """(..., 3, 3) matrices -> the rotations R maximising tr(R^T M), i.e. nearest to M in the
    Frobenius norm (roma's ``special_procrustes``), by Horn's method in float64: R is quadratic in
    the unit quaternion q, tr(R^T M) = q^T N(M) q, so q is N's top eigenvector."""
    Q = _QUAT_BASIS.to(M.device)
    N = (M.to(torch.float64).reshape(-1, 9) @ Q).view(-1, 4, 4)
    q = _TopEigenvector.apply(N)
    R = ((q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ Q.T).view(M.shape)
    return R.to(M.dtype)


def _homogeneous(rot: Tensor, t: Tensor) -> Tensor:
    """(..., 3, 3), (..., 3) -> (..., 4, 4) [rot | t; 0 0 0 1]."""
    top = torch.cat([rot, t[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def _doubling_tables(parent: Tensor) -> Tensor:
    """(steps, nb + 1) ancestor tables for pointer doubling: row k maps each bone to its ancestor
    2^k levels up, or to the sentinel nb (an identity transform) above the root."""
    nb = parent.numel()
    a = parent.clone()
    a[0] = nb  # the root's parent: the sentinel
    a = torch.cat([a, torch.tensor([nb])])
    rows = []
    while bool((a[:nb] != nb).any()):
        rows.append(a.clone())
        a = a[a]
    return torch.stack(rows) if rows else torch.empty(0, nb + 1, dtype=torch.long)
