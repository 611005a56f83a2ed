"""The soft rasteriser's PyTorch reference: a face table (``soft_table``) to soft masks, with a
hand-written backward pass (the model and its implementation notes are in ``everybody.render.soft``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from everybody.body.parts import NUM_PARTS
from everybody.render.soft_config import LOG_D_FLOOR, fits_one_pass
from everybody.render.soft_table import (
    NAFF,
    ROW_A,
    ROW_B,
    ROW_C,
    ROW_D,
    ROW_H,
    ROW_Z0,
    ROW_Z1,
    ROW_ZHI,
    ROW_ZLO,
    ReferencePlan,
)


def _span_coef(table: torch.Tensor, plan: ReferencePlan) -> tuple[torch.Tensor, torch.Tensor]:
    """Coefficients of every span: aff (7, S), with u counted from the span's first column,
    and cst (12, S). Gathered row by row (1-D gathers are the fast ones)."""
    sf = plan.spans.face
    ft = torch.empty(table.shape[0], sf.numel(), dtype=table.dtype, device=table.device)
    for r in range(table.shape[0]):
        torch.index_select(table[r], 0, sf, out=ft[r])
    aff, cst = ft[NAFF : 2 * NAFF], ft[2 * NAFF :]
    aff.addcmul_(ft[:NAFF], plan.v[None]).addcmul_(cst[:NAFF], plan.u0[None])
    return aff, cst


def _linear_terms(aff: torch.Tensor, cst: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(7, w, sp): N (3), T (3) and the plane depth z at the pairs of a chunk. u: (w, 1)."""
    return torch.addcmul(aff[:, None, :], cst[:NAFF, None, :], u)


def _geometry(lin: torch.Tensor, cst: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Edge terms of a chunk, each (3, w, sp): N, T, ov = T - clamp(T, -H, H) (overshoot of the
    foot beyond the segment) and d2k = N^2 + ov^2 = d_k^2 / sigma, the scaled squared distance
    to each edge segment."""
    n, t = lin[ROW_A], lin[ROW_C]
    hh = cst[ROW_H, None, :]
    ov = t - torch.clamp(t, -hh, hh)
    d2k = torch.addcmul(ov * ov, n, n)
    return n, t, ov, d2k


def _plane_depth(lin: torch.Tensor, cst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plane value of the normalised inverse depth and its clamp to the face's range, (w, sp)."""
    zp = lin[ROW_Z0]
    return zp, torch.clamp(zp, cst[None, ROW_ZLO], cst[None, ROW_ZHI])


def _chunk_index(base: torch.Tensor, s0: int, s1: int, w: int) -> torch.Tensor:
    """Flat accumulator index (w * sp,) of a chunk's pairs (column-major over spans)."""
    return (base[None, s0:s1] + torch.arange(w, device=base.device)[:, None]).reshape(-1)


def _column_centres(w: int, dt: torch.dtype, device: torch.device) -> torch.Tensor:
    """(w, 1) local x of the pixel centres of a span."""
    return (torch.arange(w, dtype=dt, device=device) + 0.5)[:, None]


class SoftRaster(torch.autograd.Function):
    """Face table (26, K) -> soft part masks (B, 6, H * W) or the soft silhouette (B * H * W,).

    The forward pass keeps, per pair, what the backward needs (x, the normalised weight, the
    nearest edge as a one-hot, its N and overshoot, the depth clamp state), so the backward
    is a few products and reductions per chunk.
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, plan: ReferencePlan, gamma: float, with_parts: bool):  # type: ignore[override]
        dev, dt = table.device, table.dtype
        na = plan.n_active
        logsum = torch.zeros(na, dtype=dt, device=dev)
        stash = []
        inv_g = 1.0 / gamma
        # log w_j = log D_j + zeta_j / gamma lies in [LOG_D_FLOOR, 1 / gamma] (lower pairs are
        # negligible and may underflow to 0); when that range fits the
        # dtype's exp range around a fixed offset, weights are exp(log w - offset) in one pass,
        # else (very small gamma) the per-pixel maximum is subtracted (a second pass)
        offset = 0.5 * (inv_g + LOG_D_FLOOR)  # the middle of that range
        one_pass = with_parts and fits_one_pass(inv_g, dt)
        acc = torch.zeros(na * NUM_PARTS, dtype=dt, device=dev) if with_parts else None
        wmax = None if one_pass or not with_parts else torch.full((na,), -math.inf, dtype=dt, device=dev)
        aff_all, cst_all = _span_coef(table, plan)
        for s0, s1, w in plan.spans.chunks:
            aff, cst = aff_all[:, s0:s1], cst_all[:, s0:s1]
            idx = _chunk_index(plan.base, s0, s1, w)
            lin = _linear_terms(aff, cst, _column_centres(w, dt, dev))
            n, _, ov, d2k = _geometry(lin, cst)
            nmin = n.amin(0)
            if plan.pen is not None:  # inside the face, merged internal edges are far away
                d2k = d2k.addcmul_(plan.pen[:, None, s0:s1], (nmin > 0).to(dt)[None])
            dmin = d2k.amin(0)
            x = torch.copysign(dmin, nmin)  # s d^2 / sigma, (w, sp)
            # one-hot of the nearest edge (the first one on ties), its N and overshoot
            sel = torch.empty_like(d2k)
            torch.eq(d2k[0], dmin, out=sel[0])
            torch.eq(d2k[1], dmin, out=sel[1])
            sel[1].sub_(sel[1] * sel[0])
            torch.sub(1.0, sel[0], out=sel[2]).sub_(sel[1])
            nsel = (sel * n).sum(0)
            ovsel = sel.mul(ov).sum(0)
            x = x.reshape(-1)
            l1 = F.logsigmoid(-x)  # log(1 - D)
            logsum.index_add_(0, idx, l1)
            item = [x, None, sel, nsel, ovsel, None]
            if with_parts:
                zp, zc = _plane_depth(lin, cst)
                lw = (l1 + x).add_(zc.reshape(-1), alpha=inv_g)  # log D + zeta / gamma
                if one_pass:
                    lw = lw.sub_(offset).exp_()
                    acc.index_add_(0, _chunk_index(plan.pbase, s0, s1, w), lw)
                else:
                    wmax.scatter_reduce_(0, idx, lw, "amax", include_self=True)
                item[1] = lw
                item[5] = zp - zc  # < 0 clamped low, > 0 clamped high, 0 inside
            stash.append(item)
        sil = -torch.expm1(logsum)
        ctx.plan, ctx.cfg, ctx.stash = plan, (gamma, with_parts), stash
        if not with_parts:
            ctx.save_for_backward(table, logsum)
            return torch.zeros(plan.npix, dtype=dt, device=dev).index_copy_(0, plan.active, sil)
        if not one_pass:
            for (s0, s1, w), item in zip(plan.spans.chunks, stash, strict=True):
                wt = torch.exp(item[1].sub_(wmax.index_select(0, _chunk_index(plan.base, s0, s1, w))))
                acc.index_add_(0, _chunk_index(plan.pbase, s0, s1, w), wt)
                item[1] = wt  # the weight relative to the pixel's largest, for the backward pass
        acc = acc.view(NUM_PARTS, na)
        total = acc.sum(0)
        # a pixel whose pairs all underflowed (D far below eps) has a zero silhouette too
        inv_total = torch.where(total > 0, 1.0 / total.clamp_min(torch.finfo(dt).tiny), 0.0)
        probs = acc * (sil * inv_total)
        ctx.save_for_backward(table, logsum, acc, inv_total)
        out = torch.zeros(plan.npix * NUM_PARTS, dtype=dt, device=dev)
        return out.index_copy_(0, plan.part_targets(), probs.reshape(-1)).view(plan.batch, NUM_PARTS, -1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        gamma, with_parts = ctx.cfg
        plan: ReferencePlan = ctx.plan
        na = plan.n_active
        if with_parts:
            table, logsum, acc, inv_total = ctx.saved_tensors
            dt = table.dtype
            g = grad.reshape(-1).index_select(0, plan.part_targets()).to(dt).view(NUM_PARTS, na)
            gbar = (g * acc).sum(0) * inv_total  # dLoss / dS
            fac = -torch.expm1(logsum) * inv_total
            hk = (fac * (g - gbar)).reshape(-1)  # dLoss / d log w_j, per part and pixel
        else:
            table, logsum = ctx.saved_tensors
            dt = table.dtype
            gbar = grad.reshape(-1).index_select(0, plan.active).to(dt)
        dlog = gbar.mul_(torch.exp(logsum)).neg_()  # dLoss / d(sum_j log(1 - D_j))
        dev = table.device
        inv_g = 1.0 / gamma
        gspan = torch.empty(table.shape[0], plan.v.numel(), dtype=dt, device=dev)
        for (s0, s1, w), (x, wt, sel, nsel, ovsel, zcode) in zip(plan.spans.chunks, ctx.stash, strict=True):
            sp = s1 - s0
            gaff, gcst = gspan[NAFF : 2 * NAFF, s0:s1], gspan[2 * NAFF :, s0:s1]
            ones_u = torch.ones(2, w, dtype=dt, device=dev)
            ones_u[1] = _column_centres(w, dt, dev)[:, 0]  # rows: 1, u
            idx = _chunk_index(plan.base, s0, s1, w)
            sx = torch.sigmoid(x)
            gx = dlog.index_select(0, idx).mul_(sx).neg_()  # d/dx log(1 - D) = -D
            if with_parts:
                he = hk.index_select(0, _chunk_index(plan.pbase, s0, s1, w)).mul_(wt)  # dLoss / d log w_j
                gx.addcmul_(he, 1.0 - sx)  # d/dx log D = 1 - D
                dz = he.mul_(inv_g).view(w, sp)
                m = torch.empty_like(dz)
                dzlo = dz * torch.lt(zcode, 0.0, out=m)
                dzhi = dz * torch.gt(zcode, 0.0, out=m)
                dzin = dz.sub_(dzlo).sub_(dzhi)
                r = ones_u @ dzin
                gaff[ROW_Z0] = r[0]
                gcst[ROW_Z1] = r[1]
                gcst[ROW_ZLO] = dzlo.sum(0)
                gcst[ROW_ZHI] = dzhi.sum(0)
            else:
                gaff[ROW_Z0] = 0.0
                gcst[ROW_Z1] = 0.0
                gcst[ROW_ZLO] = 0.0
                gcst[ROW_ZHI] = 0.0
            # x = sign(N_min) (N_k^2 + ov_k^2) on the nearest edge k
            gq = torch.empty(3, w, sp, dtype=dt, device=dev)
            gd = gx.view(w, sp).mul_(torch.sign(x.view(w, sp))).mul_(2.0)  # 2 dLoss / d d2k
            torch.mul(gd, nsel, out=gq[0])  # -> a, b
            torch.mul(gd, ovsel, out=gq[1])  # -> c, d
            torch.mul(gq[1], torch.sign(ovsel), out=gq[2]).neg_()  # -> half length
            rk = sel[:, None] * gq[None]  # (edge, quantity, w, sp)
            red = torch.matmul(ones_u, rk.view(9, w, sp))  # (9, 2, sp): sums and u-weighted sums
            red = red.view(3, 3, 2, sp)
            gaff[ROW_A] = red[:, 0, 0]
            gcst[ROW_B] = red[:, 0, 1]
            gaff[ROW_C] = red[:, 1, 0]
            gcst[ROW_D] = red[:, 1, 1]
            gcst[ROW_H] = red[:, 2, 0]
        # back to the face table: span-affine rows (slope * v + offset, plus the u0 shift)
        gaff = gspan[NAFF : 2 * NAFF]
        torch.mul(gaff, plan.v[None], out=gspan[:NAFF])
        gspan[2 * NAFF : 3 * NAFF].addcmul_(gaff, plan.u0[None])
        return torch.zeros_like(table).index_add_(1, plan.spans.face, gspan), None, None, None
