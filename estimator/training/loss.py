"""OPFormer training loss: two focal contrastive terms (paper eqs. training_loss, NC, similarity; METHOD.md).

For an anchor a with positive set P and negatives N (every other candidate):

    s = sum_{p in P} exp(a.p / tau) / (sum_{p in P} exp(a.p / tau) + sum_{n in N} exp(a.n / tau))
    l = -(1 - s)^gamma * ln s

* L1 (template -> image): anchors = template patches that have a corresponding image patch (``t2i_pos >= 0``); one
  positive (that image patch); negatives = all other image patches.
* L2 (image -> template): anchors = image patches with at least one positive template patch (``i2t_pos`` row);
  the positive term sums the exponentials of all positives (METHOD.md decision); negatives = the other template
  patches.
* L = lambda1 * L1 + lambda2 * L2, tau = 0.01, gamma = 1, lambda1 = lambda2 = 1.

Reduction (decision): each term is the MEAN over its anchors (``reduction="mean"``, default), so the loss scale does
not change with the number of visible patches and templates per step; the paper's plain sum over anchors is
``reduction="sum"``. A term with no anchor contributes 0 (still connected to the graph).

Stability: ln s = -softplus(logsumexp(negative logits) - logsumexp(positive logits)) in float32 and
``1 - s = -expm1(ln s)``: finite at tau = 0.01 (logits up to 100) and accurate for s near 1.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["focal_contrastive", "opformer_loss", "opformer_loss_batched"]


def _check_loss_args(tau: float, gamma: float, reduction: str) -> None:
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    if gamma < 0:
        raise ValueError(f"gamma must be >= 0, got {gamma}")
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")

def focal_contrastive(logits: Tensor, positives: Tensor, gamma: float) -> tuple[Tensor, Tensor]:
    """Per-anchor focal contrastive loss from scaled similarities.

    logits: [A, C] (a . c / tau); positives: [A, C] bool, >= 1 True per row.
    Returns (loss [A], log_s [A]).
    """
    # ln s = -ln(1 + sum_neg / sum_pos) = -softplus(lse(neg) - lse(pos)): no cancellation of two ~1/tau numbers,
    # so s close to 1 (easy anchors at tau = 0.01) keeps its relative precision.
    lse_pos = torch.logsumexp(logits.masked_fill(~positives, float("-inf")), dim=-1)
    has_neg = (~positives).any(dim=-1, keepdim=True)
    # A row without negatives would be an all -inf logsumexp, whose backward is NaN even when multiplied by 0.
    neg = torch.where(has_neg, logits.masked_fill(positives, float("-inf")), torch.zeros_like(logits))
    lse_neg = torch.where(has_neg[:, 0], torch.logsumexp(neg, dim=-1), torch.full_like(lse_pos, float("-inf")))
    log_s = -F.softplus(lse_neg - lse_pos)
    one_minus_s = -torch.expm1(log_s)
    weight = one_minus_s.pow(gamma) if gamma != 0 else torch.ones_like(log_s)
    return -weight * log_s, log_s


def opformer_loss(
    img_desc: Tensor,  # [P, d] image patch descriptors (L2-normalised)
    tmpl_desc: Tensor,  # [Q, d] template patch descriptors (L2-normalised)
    t2i_pos: Tensor,  # [Q] long: index of the positive image patch, -1 = none (anchor ignored)
    i2t_pos: Tensor,  # [P, Q] bool: positive template patches of each image patch
    tau: float = 0.01,
    gamma: float = 1.0,
    lambdas: tuple[float, float] = (1.0, 1.0),
    reduction: Literal["mean", "sum"] = "mean",
) -> tuple[Tensor, dict[str, Tensor]]:
    """L = lambda1 * L1(template -> image) + lambda2 * L2(image -> template).

    Returns (loss scalar, parts) with parts ``loss_t2i``, ``loss_i2t`` (unweighted terms), ``n_t2i``, ``n_i2t``
    (anchor counts), ``acc_t2i`` / ``acc_i2t`` (fraction of anchors whose best match is a positive); all detached.
    """
    if img_desc.dim() != 2 or tmpl_desc.dim() != 2 or img_desc.shape[1] != tmpl_desc.shape[1]:
        raise ValueError(
            f"descriptors must be [P, d] and [Q, d], got {tuple(img_desc.shape)}, {tuple(tmpl_desc.shape)}"
        )
    p, q = img_desc.shape[0], tmpl_desc.shape[0]
    if t2i_pos.shape != (q,):
        raise ValueError(f"t2i_pos must be [{q}], got {tuple(t2i_pos.shape)}")
    if i2t_pos.shape != (p, q):
        raise ValueError(f"i2t_pos must be [{p}, {q}], got {tuple(i2t_pos.shape)}")
    _check_loss_args(tau, gamma, reduction)
    t2i_pos = t2i_pos.long()
    if bool((t2i_pos >= p).any()) or bool((t2i_pos < -1).any()):
        raise ValueError(
            f"t2i_pos entries must be -1 or in [0, {p}), got range [{int(t2i_pos.min())}, {int(t2i_pos.max())}]"
        )
    img = img_desc.float()
    tmpl = tmpl_desc.float()

    # L1: template anchors against all image patches.
    a1 = (t2i_pos >= 0).nonzero().squeeze(1)
    logits1 = tmpl.index_select(0, a1) @ img.T / tau  # [A1, P]
    pos1 = torch.zeros_like(logits1, dtype=torch.bool)
    pos1[torch.arange(a1.numel(), device=a1.device), t2i_pos[a1]] = True
    l1, _ = focal_contrastive(logits1, pos1, gamma)

    # L2: image anchors against all template patches, positive set summed.
    i2t_pos = i2t_pos.bool()
    a2 = i2t_pos.any(dim=1).nonzero().squeeze(1)
    logits2 = img.index_select(0, a2) @ tmpl.T / tau  # [A2, Q]
    pos2 = i2t_pos.index_select(0, a2)
    l2, _ = focal_contrastive(logits2, pos2, gamma)

    def reduce(x: Tensor) -> Tensor:
        return x.sum() / max(x.numel(), 1) if reduction == "mean" else x.sum()

    term1, term2 = reduce(l1), reduce(l2)
    loss = lambdas[0] * term1 + lambdas[1] * term2
    with torch.no_grad():
        acc1 = (pos1.gather(1, logits1.argmax(1, keepdim=True)).float().mean() if a1.numel() else logits1.new_zeros(()))
        acc2 = (pos2.gather(1, logits2.argmax(1, keepdim=True)).float().mean() if a2.numel() else logits2.new_zeros(()))
    parts = {
        "loss_t2i": term1.detach(),
        "loss_i2t": term2.detach(),
        "n_t2i": torch.tensor(a1.numel()),
        "n_i2t": torch.tensor(a2.numel()),
        "acc_t2i": acc1,
        "acc_i2t": acc2,
    }
    return loss, parts


# A finite stand-in for -inf in masked logits: exp(_MASKED - m) is exactly 0 in float32 for any finite row maximum m,
# so rows with at least one live entry give bit-for-bit the -inf result, while an all-masked row (a padding anchor, or
# an anchor without negatives) stays finite in forward AND backward (an all -inf logsumexp has a NaN gradient).
_MASKED = -1e30


def _focal_masked(logits: Tensor, positives: Tensor, candidates: Tensor | None, gamma: float) -> tuple[Tensor, Tensor]:
    """:func:`focal_contrastive` over the ``candidates`` of each row only (the others are absent, not negatives).

    logits, positives, candidates: [..., C] (broadcastable; positives implies candidates; None = all). Returns
    (loss [...], log_s [...]); rows without a positive are garbage-but-finite (the caller masks them out).
    """
    lse_pos = torch.logsumexp(logits.masked_fill(~positives, _MASKED), dim=-1)
    not_neg = positives if candidates is None else positives | ~candidates
    lse_neg = torch.logsumexp(logits.masked_fill(not_neg, _MASKED), dim=-1)
    # No negative: lse_neg ~ -1e30, softplus(-1e30) = 0 exactly -> log_s = 0, loss 0 (as the -inf reference).
    log_s = -F.softplus(lse_neg - lse_pos)
    one_minus_s = -torch.expm1(log_s)
    weight = one_minus_s.pow(gamma) if gamma != 0 else torch.ones_like(log_s)
    return -weight * log_s, log_s


def opformer_loss_batched(
    img_desc: Tensor,  # [*, P, d] image patch descriptors (L2-normalised)
    tmpl_desc: Tensor,  # [*, Q, d] template patch descriptors (L2-normalised), padded
    t2i_pos: Tensor,  # [*', Q] long (broadcastable to [*, Q]): positive image patch per template patch, -1 = none
    i2t_pos: Tensor,  # [*', P, Q] bool (broadcastable): positive template patches of each image patch
    tmpl_keep: Tensor | None = None,  # [*', Q] bool (broadcastable): real template patches (False = padding)
    tau: float = 0.01,
    gamma: float = 1.0,
    lambdas: tuple[float, float] = (1.0, 1.0),
    reduction: Literal["mean", "sum"] = "mean",
) -> tuple[Tensor, dict[str, Tensor]]:
    """Many independent :func:`opformer_loss` problems (leading dims ``*``, e.g. [B, L]) in one pass, no host sync.

    Problem n equals ``opformer_loss(img_desc[n], tmpl_desc[n][keep], t2i_pos[n][keep], i2t_pos[n][:, keep])`` with
    ``keep = tmpl_keep[n]``: a padded template patch is neither an anchor of L1 nor a candidate (positive or
    negative) of L2. The targets may have size-1 leading dims (one set shared by every decoder layer, say). Returns
    (loss [*], parts) with every part a detached [*] tensor (``loss_t2i``, ``loss_i2t``, ``n_t2i``, ``n_i2t`` (float),
    ``acc_t2i``, ``acc_i2t``), each as :func:`opformer_loss` gives it for that problem.

    Unlike :func:`opformer_loss`, the range of ``t2i_pos`` is checked only for CPU tensors (on the device that check
    would be a host sync per step).
    """
    if img_desc.dim() < 2 or tmpl_desc.dim() != img_desc.dim() or img_desc.shape[:-2] != tmpl_desc.shape[:-2] or \
            img_desc.shape[-1] != tmpl_desc.shape[-1]:  # fmt: skip
        raise ValueError(f"descriptors must be [*, P, d] and [*, Q, d], got {tuple(img_desc.shape)}, "
                         f"{tuple(tmpl_desc.shape)}")  # fmt: skip
    lead, p, q = tuple(img_desc.shape[:-2]), img_desc.shape[-2], tmpl_desc.shape[-2]

    def fits(x: Tensor, tail: tuple[int, ...]) -> bool:
        if x.dim() != len(lead) + len(tail) or tuple(x.shape[len(lead):]) != tail:
            return False
        return all(a in (1, b) for a, b in zip(x.shape[: len(lead)], lead))

    if not fits(t2i_pos, (q,)):
        raise ValueError(f"t2i_pos must be [{', '.join(map(str, lead + (q,)))}] (size-1 leading dims allowed), got "
                         f"{tuple(t2i_pos.shape)}")  # fmt: skip
    if not fits(i2t_pos, (p, q)):
        raise ValueError(f"i2t_pos must be [{', '.join(map(str, lead + (p, q)))}] (size-1 leading dims allowed), "
                         f"got {tuple(i2t_pos.shape)}")  # fmt: skip
    if tmpl_keep is not None and not fits(tmpl_keep, (q,)):
        raise ValueError(f"tmpl_keep must be [{', '.join(map(str, lead + (q,)))}], got {tuple(tmpl_keep.shape)}")
    _check_loss_args(tau, gamma, reduction)
    t2i_pos = t2i_pos.long()
    if t2i_pos.device.type == "cpu" and (bool((t2i_pos >= p).any()) or bool((t2i_pos < -1).any())):
        raise ValueError(f"t2i_pos entries must be -1 or in [0, {p}), got range [{int(t2i_pos.min())}, "
                         f"{int(t2i_pos.max())}]")  # fmt: skip
    keep = torch.ones_like(t2i_pos, dtype=torch.bool) if tmpl_keep is None else tmpl_keep.bool()
    # One similarity matrix serves both directions: L1 reads its columns, L2 its rows.
    sim = torch.matmul(img_desc.float(), tmpl_desc.float().transpose(-1, -2)) / tau  # [*, P, Q]

    # L1: anchors = kept template patches with a positive; candidates = every image patch (the columns of sim). One
    # positive, so its logsumexp is the logit itself (exactly, as logsumexp of one finite entry) and the negatives
    # are the column with that entry masked: a gather and a scatter instead of two [*, P, Q] masks.
    a1 = keep & (t2i_pos >= 0)  # [*', Q]
    idx1 = t2i_pos.clamp_min(0).expand(*lead, q)[..., None, :]  # [*, 1, Q]
    lse_pos1 = sim.gather(-2, idx1)[..., 0, :]  # [*, Q]
    lse_neg1 = torch.logsumexp(sim.scatter(-2, idx1, _MASKED), dim=-2)  # [*, Q]
    log_s1 = -F.softplus(lse_neg1 - lse_pos1)
    l1 = -(-torch.expm1(log_s1)).pow(gamma) * log_s1 if gamma != 0 else -log_s1
    l1 = torch.where(a1, l1, torch.zeros_like(l1))

    # L2: anchors = image patches with a kept positive; candidates = the kept template patches.
    cand2 = keep[..., None, :]  # [*', 1, Q]
    pos2 = i2t_pos.bool() & cand2  # [*', P, Q]
    a2 = pos2.any(dim=-1)  # [*', P]
    l2, _ = _focal_masked(sim, pos2, cand2, gamma)  # [*, P]
    l2 = torch.where(a2, l2, torch.zeros_like(l2))

    n1 = a1.sum(-1).float().expand(lead)  # [*]
    n2 = a2.sum(-1).float().expand(lead)
    term1, term2 = l1.sum(-1), l2.sum(-1)
    if reduction == "mean":
        term1, term2 = term1 / n1.clamp_min(1), term2 / n2.clamp_min(1)
    loss = lambdas[0] * term1 + lambdas[1] * term2  # [*]
    with torch.no_grad():
        hit1 = (sim.argmax(-2) == t2i_pos) & a1  # [*, Q]: L1 has one positive per anchor
        best2 = sim.masked_fill(~cand2, _MASKED).argmax(-1, keepdim=True)  # [*, P, 1]
        hit2 = pos2.expand(sim.shape).gather(-1, best2)[..., 0] & a2  # [*, P]
        acc1 = hit1.sum(-1).float() / n1.clamp_min(1)
        acc2 = hit2.sum(-1).float() / n2.clamp_min(1)
    parts = {"loss_t2i": term1.detach(), "loss_i2t": term2.detach(), "n_t2i": n1, "n_i2t": n2, "acc_t2i": acc1,
             "acc_i2t": acc2}  # fmt: skip
    return loss, parts
