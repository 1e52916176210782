"""Test crop <-> templates patch matching: template voting, neighbour views, dual-softmax mutual nearest neighbours.

The paper (Sec. "Correspondence matching and 6D pose estimation"): descriptors of decoder layers 2, 3, 4; each test
patch votes for the template holding its best match; the top-voted template plus its icosphere neighbours are kept;
correspondences come from each kept template independently, filtered by a dual softmax with a threshold (mutual
nearest neighbours). Decisions where the paper is silent:

* Similarity of test patch p and template patch m = mean over the L selected layers of the per-layer cosine
  similarity, ``S = (1/L) sum_l <a_l(p), t_l(m)>``. The descriptors are unit norm per layer, so this is the cosine
  similarity of the concatenated descriptors (norm sqrt(L)) and costs one matmul over ``L * d`` channels.
* Voting: only foreground test patches vote (all patches, or those inside the detection mask when one is given);
  background template patches (``template_fg`` False) take no part: descriptors of every patch are reduced to the
  foreground ones (the decoder already returns only those), so they never win. Vote ties are broken by the
  summed winning similarity, then by the lower template index (deterministic).
* Kept templates: the top-voted one first, then its one-ring icosphere neighbours (6, or 5 at the 12 original
  icosahedron vertices; views missing from the set are dropped), in ``TemplateSet.neighbours`` order.
* Dual softmax per kept template over (foreground test patches) x (foreground patches of that template):
  ``P = softmax_rows(S / tau) * softmax_cols(S / tau)``; a pair (i, j) is kept when j is i's row argmax, i is j's
  column argmax and ``P[i, j] > threshold``. Defaults ``tau = 0.01`` (the training loss temperature: the
  descriptors are trained so that a softmax of cosine similarity / 0.01 puts its mass on the true match, so the dual
  softmax at that temperature is calibrated) and ``threshold = 0.2`` (LoFTR's; two equally good neighbouring
  candidates on both sides still give 0.5 * 0.5 = 0.25).
* Graceful degradation (``MatchConfig.min_matches``, 32): descriptors that are unsure (objects unlike the training
  data) give flat dual softmaxes, and the threshold then leaves 0-3 pairs per template, too few for PnP. A kept
  template with fewer than ``min_matches`` pairs is topped up to that number with its best remaining candidates:
  mutual nearest neighbours under the threshold first, then one-way nearest neighbours (each test patch's best
  template patch, at most one test patch per template patch and none on a template patch a mutual pair holds), each
  tier by cosine similarity. RANSAC then sorts them out; the added pairs are flagged (``relaxed``). The default is
  a measured trade-off (BENCHMARKS.md): more pairs raise the share of instances with a pose and the AR of a model
  whose probabilities fall under the threshold, at a PnP cost that grows with the pairs.
* Everything is computed in float32 (bf16 similarities would move tau = 0.01 logits by ~0.4). The one exception
  is the voting similarity on CUDA (``MatchConfig.vote_tf32``): TF32 tensor cores (10-bit mantissa inputs, float32
  accumulation, error ~1e-4 on a cosine) for the B x P x M_fg matmul, the largest of the estimator after the
  network (0.5-1 TFLOP for 10 instances x 42 templates of 420 px, by their share of foreground patches); voting
  only takes an argmax over templates. The
  dual softmax (the tau-sensitive part) keeps float32 accuracy; on CUDA (``MatchConfig.softmax_3xtf32``) its matmul
  runs as three TF32 products of a high / low split of each operand (hi = the operand truncated to TF32's 10
  mantissa bits, lo = the exact rest: a b ~ ah bh + ah bl + al bh, error ~1e-6 of |a||b|), ~2.5x faster than a
  float32 GEMM without tensor cores (BENCHMARKS.md, estimator latency).
* Output: one :class:`BatchedMatches` for all instances (flat index tensors + per-instance votes / kept templates),
  read back to the host in one copy (``to_numpy``) or split into per-instance :class:`Matches` (``split``); no
  per-instance host syncs.

Shapes: B instances, L layers, P test patches, N templates of Pt patches each, M = N * Pt (M_fg of them foreground),
D = L * d.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

import torch
from torch import Tensor

__all__ = ["BatchedMatches", "MatchConfig", "Matches", "match_descriptors", "match_descriptors_batched",
           "neighbour_table", "similarity", "split_tf32"]


@dataclass(frozen=True)
class MatchConfig:
    temperature: float = 0.01  # dual-softmax temperature on cosine similarity
    threshold: float = 0.2  # minimum dual-softmax probability of a kept mutual nearest neighbour
    use_neighbours: bool = True  # keep the top template's icosphere neighbours (paper: yes)
    layers: tuple[int, ...] | None = None  # indices into the descriptors' layer axis; None = all (= decoder 2, 3, 4)
    max_sim_elements: int = 2**27  # cap on B * P * M similarities held at once during voting (512 MB in float32)
    vote_tf32: bool = True  # CUDA only: TF32 tensor cores for the voting matmul (see the module notes)
    softmax_3xtf32: bool = True  # CUDA only: the dual-softmax matmul as 3 split TF32 products (float32 accuracy)
    # A kept template with fewer pairs than this after the threshold is topped up with its best other candidates
    # (mutual NNs, then one-way NNs, by similarity: see the module notes); 0 = the strict filter only.
    min_matches: int = 32

    def __post_init__(self) -> None:
        if self.min_matches < 0:
            raise ValueError(f"MatchConfig.min_matches must be >= 0, got {self.min_matches}")
        if not self.temperature > 0:
            raise ValueError(f"MatchConfig.temperature must be > 0, got {self.temperature}")
        if not 0 <= self.threshold < 1:
            raise ValueError(f"MatchConfig.threshold must be in [0, 1), got {self.threshold}")


@dataclass
class Matches:
    """Correspondences of one instance (all tensors on the descriptors' device)."""

    test_patch: Tensor  # [K] long, index into the test grid (row-major, i * Wp + j)
    template: Tensor  # [K] long, template (view) index
    template_patch: Tensor  # [K] long, index into that template's grid (row-major)
    prob: Tensor  # [K] float32 dual-softmax probability
    sim: Tensor  # [K] float32 cosine similarity
    votes: Tensor  # [N] long vote histogram
    top_template: int  # -1 when nothing voted
    kept_templates: list[int]  # top template first, then its neighbours
    num_fg_test_patches: int  # patches that voted
    relaxed: Tensor | None = None  # [K] bool, added by the min_matches top-up (None: no top-up ran)

    def __len__(self) -> int:
        return int(self.test_patch.numel())

    def for_template(self, view: int) -> tuple[Tensor, Tensor]:
        """(test_patch [k], template_patch [k]) of the matches with template ``view``."""
        sel = self.template == view
        return self.test_patch[sel], self.template_patch[sel]


@dataclass
class BatchedMatches:
    """Correspondences of B instances as flat tensors (on the descriptors' device), ordered by instance.

    Row k of the flat tensors is one mutual nearest neighbour of instance ``instance[k]``.
    """

    instance: Tensor  # [K] long
    test_patch: Tensor  # [K] long
    template: Tensor  # [K] long, template (view) index
    template_patch: Tensor  # [K] long
    prob: Tensor  # [K] float32
    sim: Tensor  # [K] float32
    votes: Tensor  # [B, N] long
    top: Tensor  # [B] long, -1 when nothing voted
    kept: Tensor  # [B, Kk] long, top template then its neighbours, -1 padded (all -1 when nothing voted)
    num_fg: Tensor  # [B] long, test patches that voted
    relaxed: Tensor | None = None  # [K] bool, the pair was added by the min_matches top-up (None: no top-up ran)

    def _host(self) -> dict[str, np.ndarray]:
        """The index tensors on the host, through one device -> host copy."""
        B, N = self.votes.shape
        relaxed = self.relaxed if self.relaxed is not None else torch.zeros_like(self.instance, dtype=torch.bool)
        cols = torch.stack([self.instance, self.test_patch, self.template, self.template_patch, relaxed.long()])
        flat = torch.cat([cols.reshape(-1), self.votes.reshape(-1), self.top, self.kept.reshape(-1), self.num_fg])
        flat = flat.cpu().numpy()
        K, Kk = self.instance.numel(), self.kept.shape[1]
        o = 5 * K
        cols = flat[:o].reshape(5, K)
        votes = flat[o : o + B * N].reshape(B, N)
        o += B * N
        top = flat[o : o + B]
        kept = flat[o + B : o + B + B * Kk].reshape(B, Kk)
        num_fg = flat[o + B + B * Kk :]
        return {"instance": cols[0], "test_patch": cols[1], "template": cols[2], "template_patch": cols[3],
                "relaxed": cols[4].astype(bool), "votes": votes, "top": top, "kept": kept,
                "num_fg": num_fg}  # fmt: skip

    def to_numpy(self) -> list[dict]:
        """Per instance: test_patch, template, template_patch (int64 arrays), relaxed (bool array), votes, top, kept
        (list), num_fg."""
        h = self._host()
        bounds = np.searchsorted(h["instance"], np.arange(len(h["top"]) + 1))
        return [{"test_patch": h["test_patch"][a:b], "template": h["template"][a:b],
                 "template_patch": h["template_patch"][a:b], "relaxed": h["relaxed"][a:b], "votes": h["votes"][i],
                 "top": int(h["top"][i]),
                 "kept": [int(v) for v in h["kept"][i] if v >= 0], "num_fg": int(h["num_fg"][i])}
                for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]  # fmt: skip

    def split(self) -> list[Matches]:
        """Per-instance :class:`Matches` (device tensors; one host copy for the bookkeeping)."""
        h = self._host()
        counts = np.bincount(h["instance"], minlength=len(h["top"])).tolist()
        parts = [torch.split(x, counts) for x in (self.test_patch, self.template, self.template_patch, self.prob,
                                                  self.sim)]  # fmt: skip
        relaxed = torch.split(self.relaxed, counts) if self.relaxed is not None else None
        return [Matches(test_patch=parts[0][i], template=parts[1][i], template_patch=parts[2][i], prob=parts[3][i],
                        sim=parts[4][i], votes=self.votes[i], top_template=int(h["top"][i]),
                        kept_templates=[int(v) for v in h["kept"][i] if v >= 0],
                        num_fg_test_patches=int(h["num_fg"][i]), relaxed=None if relaxed is None else relaxed[i])
                for i in range(len(counts))]  # fmt: skip


@contextmanager
def _tf32(enabled: bool) -> Iterator[None]:
    """TF32 float32 matmuls inside the block (the precision setting both of torch's TF32 APIs agree with)."""
    if not enabled:
        yield
        return
    old = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("high")
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(old)


def split_tf32(x: Tensor) -> tuple[Tensor, Tensor]:
    """(hi, lo) float32 with hi + lo == x exactly: hi keeps TF32's 10 mantissa bits (the low 13 bits of float32's 23
    cleared, so a tensor core reads it unchanged), lo = x - hi (exact in float32; a tensor core keeps its top 10 bits,
    i.e. x to ~2^-21 relative)."""
    hi = (x.contiguous().view(torch.int32) & -8192).view(torch.float32).view_as(x)
    return hi, x - hi


def _bmm_nt_3xtf32(a: Tensor, b: Tensor) -> Tensor:
    """a [n, i, k] @ b[n, j, k]^T in float32 accuracy from three TF32 products (the lo x lo term, ~2^-22, dropped)."""
    ah, al = split_tf32(a)
    bh, bl = split_tf32(b)
    bh, bl = bh.transpose(1, 2), bl.transpose(1, 2)
    with _tf32(True):
        out = torch.bmm(ah, bh)
        out.baddbmm_(ah, bl).baddbmm_(al, bh)
    return out


def neighbour_table(neighbours: Sequence[Sequence[int]], device: torch.device | str | None = None) -> Tensor:
    """``TemplateSet.neighbours`` (list of view-index lists) -> [N, max_deg] long padded with -1."""
    n = len(neighbours)
    width = max((len(nb) for nb in neighbours), default=0)
    out = torch.full((n, width), -1, dtype=torch.long)
    for i, nb in enumerate(neighbours):
        if len(nb):
            out[i, : len(nb)] = torch.as_tensor(list(nb), dtype=torch.long)
    if n and (out.max() >= n):
        raise ValueError(f"neighbour table refers to view {int(out.max())} of only {n} views")
    return out.to(device)


def _select_layers(desc: Tensor, layers: tuple[int, ...] | None) -> Tensor:
    """[B, L, X, d] -> [B, X, L' * d] float32: the selected layers of each patch side by side.

    A view when the storage is patch-major (as the decoder returns it), a copy otherwise. The layer average of the
    per-layer cosines is then ONE matmul over L' * d channels.
    """
    if desc.dim() != 4:
        raise ValueError(f"descriptors must be [B, L, patches, d], got shape {tuple(desc.shape)}")
    if layers is not None:
        desc = desc[:, list(layers)]
    b, n_layers, x, d = desc.shape
    return desc.float().transpose(1, 2).reshape(b, x, n_layers * d)


def _cross(a: Tensor, t: Tensor) -> Tensor:
    """a [b, P, D] @ t [1 or b, X, D]^T -> [b, P, X]; a shared t is one GEMM over all of a's rows (never expanded)."""
    if t.shape[0] == 1:
        return torch.matmul(a, t[0].transpose(0, 1))
    return torch.bmm(a, t.transpose(1, 2))


def similarity(image: Tensor, templates: Tensor, layers: tuple[int, ...] | None = None) -> Tensor:
    """Layer-averaged cosine similarity. image [B, L, P, d], templates [B or 1, L, M, d] -> [B, P, M]."""
    n_layers = image.shape[1] if layers is None else len(layers)
    return _cross(_select_layers(image, layers) / n_layers, _select_layers(templates, layers))


def match_descriptors(
    image: Tensor,  # [B, L, P, d] unit-norm test-crop descriptors
    templates: Tensor,  # [B or 1, L, N * Pt or M_fg, d] unit-norm template descriptors (all or foreground patches)
    template_fg: Tensor,  # [N * Pt] bool
    n_templates: int,
    neighbours: Tensor | Sequence[Sequence[int]],  # [N, deg] long padded with -1, or TemplateSet.neighbours
    test_fg: Tensor | None = None,  # [B, P] bool; None = every test patch is foreground
    config: MatchConfig | None = None,
) -> list[Matches]:
    """Vote for a template, keep it and its neighbours, and match each kept template by dual-softmax MNN."""
    return match_descriptors_batched(image, templates, template_fg, n_templates, neighbours, test_fg, config).split()


def match_descriptors_batched(
    image: Tensor,  # [B, L, P, d] unit-norm test-crop descriptors
    templates: Tensor,  # [B or 1, L, N * Pt or M_fg, d] unit-norm template descriptors (all or foreground patches)
    template_fg: Tensor,  # [N * Pt] bool
    n_templates: int,
    neighbours: Tensor | Sequence[Sequence[int]],  # [N, deg] long padded with -1, or TemplateSet.neighbours
    test_fg: Tensor | None = None,  # [B, P] bool; None = every test patch is foreground
    config: MatchConfig | None = None,
    template_fg_index: Tensor | None = None,  # [M_fg] long = template_fg.nonzero(), when the caller has it cached
) -> BatchedMatches:
    """:func:`match_descriptors` for all instances at once, as one :class:`BatchedMatches`.

    Host syncs: one (the kept pairs' ``nonzero``) per chunk of instances, plus one for ``template_fg.nonzero()``
    unless ``template_fg_index`` is given.
    """
    cfg = config or MatchConfig()
    dev = image.device
    B, L, P, d = image.shape
    if templates.dim() != 4 or templates.shape[0] not in (1, B) or templates.shape[1] != L or templates.shape[3] != d:
        raise ValueError(f"template descriptors {tuple(templates.shape)} do not fit image descriptors "
                         f"{tuple(image.shape)}")  # fmt: skip
    template_fg = template_fg.to(dev).bool().reshape(-1)
    M = template_fg.numel()
    fg_index = template_fg.nonzero().squeeze(1) if template_fg_index is None else template_fg_index.to(dev)  # [M_fg]
    if templates.shape[2] not in (M, fg_index.numel()):
        raise ValueError(f"{templates.shape[2]} template descriptors fit neither the {M} template patches of "
                         f"template_fg nor their {fg_index.numel()} foreground ones")
    N = int(n_templates)
    if N <= 0 or M % N:
        raise ValueError(f"{M} template patches are not a whole number of patches for {N} templates")
    Pt = M // N
    if templates.shape[2] == M:  # descriptors at every patch: keep the foreground ones
        templates = templates.index_select(2, fg_index)
    if test_fg is None:
        test_fg = torch.ones(B, P, dtype=torch.bool, device=dev)
    test_fg = test_fg.to(dev).bool().reshape(B, P)
    if not isinstance(neighbours, Tensor):
        neighbours = neighbour_table(neighbours)
    neighbours = neighbours.to(dev).long()
    if neighbours.shape[0] != N:
        raise ValueError(f"neighbour table has {neighbours.shape[0]} rows for {N} templates")
    if not cfg.use_neighbours:
        neighbours = neighbours[:, :0]

    n_layers = L if cfg.layers is None else len(cfg.layers)
    a = _select_layers(image, cfg.layers) / n_layers  # [B, P, D]; the layer average folded into one side once
    t = _select_layers(templates, cfg.layers)  # [Bt, M_fg, D]
    D = a.shape[-1]

    # ---- voting over the foreground template patches, in chunks of instances so B * P * M_fg stays bounded
    votes = torch.zeros(B, N, dtype=torch.long, device=dev)
    vote_sim = torch.zeros(B, N, dtype=torch.float32, device=dev)
    m_fg = fg_index.numel()
    step = max(1, cfg.max_sim_elements // max(1, P * m_fg))
    for s in range(0, B if m_fg else 0, step):
        e = min(B, s + step)
        ts = t if t.shape[0] == 1 else t[s:e]
        with _tf32(cfg.vote_tf32 and dev.type == "cuda"):
            sim = _cross(a[s:e], ts)  # [b, P, M_fg]
        best, idx = sim.max(dim=2)  # [b, P]
        del sim
        view = fg_index[idx] // Pt
        ok = test_fg[s:e] & torch.isfinite(best)
        w = ok.long()
        votes[s:e].scatter_add_(1, view, w)
        vote_sim[s:e].scatter_add_(1, view, torch.where(ok, best.clamp_min(0.0), torch.zeros_like(best)))
    # Lexicographic (votes, summed similarity): the similarity sum of one template is < P + 1.
    key = votes.double() + vote_sim.double() / (P + 1.0)
    top = key.argmax(dim=1)  # [B]
    has_votes = votes.sum(1) > 0

    # ---- kept templates: top + neighbours -> [B, K] (padded with -1)
    kept = torch.cat([top[:, None], neighbours[top]], dim=1)
    kept = torch.where(has_votes[:, None], kept, torch.full_like(kept, -1))
    Kk = kept.shape[1]
    kept_valid = kept >= 0  # [B, K]
    kept_idx = kept.clamp_min(0)

    # ---- dual softmax per (instance, kept template), in chunks of instances: S [b, K, P, Pt]
    # Each kept template's patches are gathered from the foreground descriptors; a background patch reads row 0
    # (any row: it is masked out by fg_k below).
    slot = torch.zeros(M, dtype=torch.long, device=dev)
    slot[fg_index] = torch.arange(m_fg, device=dev)
    slot = slot.reshape(N, Pt)
    fg_all = template_fg.reshape(N, Pt)
    if m_fg == 0:
        t = t.new_zeros(t.shape[0], 1, D)
    parts: list[tuple[Tensor, ...]] = []
    step = max(1, cfg.max_sim_elements // max(1, Kk * P * Pt))
    for s in range(0, B, step):
        e = min(B, s + step)
        kidx = kept_idx[s:e]
        kval = kept_valid[s:e]
        sk = slot[kidx]  # [b, K, Pt]
        b = e - s
        tk = t[0][sk] if t.shape[0] == 1 else t[torch.arange(s, e, device=dev)[:, None, None], sk]  # [b, K, Pt, D]
        fg_k = fg_all[kidx] & kval[..., None]  # [b, K, Pt]
        tf = test_fg[s:e]
        # One batched GEMM per instance over its K kept templates: [b, P, K * Pt], viewed as [b, K, P, Pt].
        tkf = tk.reshape(b, Kk * Pt, D)
        if cfg.softmax_3xtf32 and dev.type == "cuda":
            S = _bmm_nt_3xtf32(a[s:e], tkf)
        else:
            S = torch.bmm(a[s:e], tkf.transpose(1, 2))
        S = S.unflatten(2, (Kk, Pt)).transpose(1, 2)
        keep, extra, row_p, row_j = _dual_softmax_pairs(S, tf, fg_k, kval, cfg)
        bi, ki, pi = keep.nonzero(as_tuple=True)  # row-major: ordered by instance (the chunk's one host sync)
        j = row_j[bi, ki, pi]
        parts.append((bi + s, pi, kept[bi + s, ki], j, row_p[bi, ki, pi], S[bi, ki, pi, j], extra[bi, ki, pi]))
    if not parts:  # no instances
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        parts.append((empty, empty, empty, empty, empty.float(), empty.float(), empty.bool()))
    inst, test_patch, view, tpatch, prob_k, sim_k, relaxed = (torch.cat(c) for c in zip(*parts))
    return BatchedMatches(instance=inst, test_patch=test_patch, template=view, template_patch=tpatch, prob=prob_k,
                          sim=sim_k, votes=votes, top=torch.where(has_votes, top, -1), kept=kept,
                          num_fg=test_fg.sum(1), relaxed=relaxed if cfg.min_matches > 0 else None)  # fmt: skip


def _dual_softmax_pairs(S: Tensor, test_fg: Tensor, fg_k: Tensor, kept_valid: Tensor, cfg: MatchConfig
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Kept pairs of the similarities S [b, K, P, Pt] of b instances x K kept templates.

    test_fg [b, P], fg_k [b, K, Pt] (foreground template patches of valid kept templates), kept_valid [b, K] bool.
    Returns (keep [b, K, P] bool: the test patch's pair is kept, extra [b, K, P]: kept by the min_matches top-up,
    row_p [b, K, P] dual-softmax probability and row_j [b, K, P] long template patch of each test patch's pair).
    """
    valid = test_fg[:, None, :, None] & fg_k[:, :, None, :]
    logits = torch.where(valid, S / cfg.temperature, torch.full_like(S, -1e9))
    prob = torch.softmax(logits, dim=-1) * torch.softmax(logits, dim=-2)
    del logits
    prob = torch.where(valid, prob, torch.zeros_like(prob))
    row_p, row_j = prob.max(dim=-1)  # [b, K, P]
    col_i = prob.argmax(dim=-2)  # [b, K, Pt]
    del prob
    mutual = col_i.gather(-1, row_j) == torch.arange(S.shape[2], device=S.device)
    cand = test_fg[:, None, :] & kept_valid[..., None] & valid.gather(-1, row_j[..., None])[..., 0]
    keep = mutual & (row_p > cfg.threshold) & cand
    extra = torch.zeros_like(keep)
    if cfg.min_matches > 0:
        extra = _top_up(keep, mutual, cand, row_j, S.gather(-1, row_j[..., None])[..., 0], cfg.min_matches)
        keep |= extra
    return keep, extra, row_p, row_j


def _top_up(keep: Tensor, mutual: Tensor, cand: Tensor, row_j: Tensor, row_s: Tensor, k_min: int) -> Tensor:
    """The pairs that top each (instance, template) up to ``k_min`` kept pairs, as a [b, K, P] bool mask.

    keep / mutual / cand [b, K, P] bool: kept by the threshold / mutual NN / a usable pair (foreground on both sides);
    row_j [b, K, P] long: each test patch's best template patch (dual softmax); row_s [b, K, P]: its similarity.
    Mutual pairs rank before one-way ones, each by similarity. A one-way pair is a candidate only when it is the most
    similar test patch of its template patch and no mutual pair holds that template patch (one 3D point, one pair).
    """
    b, K, P = keep.shape
    n_cols = int(row_j.max()) + 1 if row_j.numel() else 1
    extra = cand & ~keep
    one_way = extra & ~mutual
    held = torch.zeros(b, K, n_cols, device=keep.device).scatter_reduce_(-1, row_j, (mutual & cand).float(), "amax")
    neg = torch.full_like(row_s, -torch.inf)
    best = torch.full((b, K, n_cols), -torch.inf, device=keep.device)
    best = best.scatter_reduce_(-1, row_j, torch.where(one_way, row_s, neg), "amax")
    one_way_ok = (row_s >= best.gather(-1, row_j)) & (held.gather(-1, row_j) == 0)
    extra &= mutual | one_way_ok
    key = torch.where(extra, row_s + 4.0 * mutual.float(), neg)  # similarities lie in [-1, 1]: mutual first
    need = (k_min - keep.sum(-1)).clamp_min(0)  # [b, K]
    k = min(int(k_min), P)
    vals, idx = key.topk(k, dim=-1)
    sel = (torch.arange(k, device=keep.device) < need[..., None]) & torch.isfinite(vals)
    return torch.zeros_like(keep).scatter_(-1, idx, sel)
