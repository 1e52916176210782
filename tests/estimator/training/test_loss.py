import math

import pytest
import torch
import torch.nn.functional as F

from opformer_mf.estimator.training.loss import opformer_loss

# Unit 2D descriptors at known angles, so every dot product is a cosine we can write down.
IMG_ANGLES = [0.0, 0.5, 1.4]  # P = 3 image patches
TMPL_ANGLES = [0.1, 2.0, 1.3, 0.6]  # Q = 4 template patches
T2I = [0, -1, 2, 1]  # template 1 has no positive -> 3 anchors for L1
I2T = [  # image patch 2 has no positive -> 2 anchors for L2; patch 0 has a positive SET {0, 3}
    [True, False, False, True],
    [False, False, True, False],
    [False, False, False, False],
]


def _unit(angles):
    return torch.tensor([[math.cos(a), math.sin(a)] for a in angles], dtype=torch.float32)


def _by_hand(tau, gamma, img=IMG_ANGLES, tmpl=TMPL_ANGLES, t2i=T2I, i2t=I2T):
    """Plain-python version of the paper's eqs. (mean over anchors)."""
    def dot(a, b):
        return math.cos(a - b)

    def focal(s):
        return -((1 - s) ** gamma) * math.log(s)

    l1 = []
    for q, pos in enumerate(t2i):
        if pos < 0:
            continue
        e = [math.exp(dot(tmpl[q], a) / tau) for a in img]
        l1.append(focal(e[pos] / sum(e)))
    l2 = []
    for p, row in enumerate(i2t):
        if not any(row):
            continue
        e = [math.exp(dot(img[p], b) / tau) for b in tmpl]
        num = sum(x for x, is_pos in zip(e, row) if is_pos)
        l2.append(focal(num / sum(e)))
    return sum(l1) / len(l1), sum(l2) / len(l2), len(l1), len(l2)


def _call(tau=0.01, gamma=1.0, lambdas=(1.0, 1.0), **kw):
    return opformer_loss(_unit(IMG_ANGLES), _unit(TMPL_ANGLES), torch.tensor(T2I), torch.tensor(I2T),
                         tau=tau, gamma=gamma, lambdas=lambdas, **kw)


@pytest.mark.parametrize("tau, gamma", [(0.5, 1.0), (0.1, 1.0), (0.5, 2.0), (0.3, 0.0)])
def test_matches_hand_computation(tau, gamma):
    l1, l2, n1, n2 = _by_hand(tau, gamma)
    loss, parts = _call(tau=tau, gamma=gamma)
    assert (int(parts["n_t2i"]), int(parts["n_i2t"])) == (n1, n2) == (3, 2)
    assert parts["loss_t2i"].item() == pytest.approx(l1, rel=1e-5)
    assert parts["loss_i2t"].item() == pytest.approx(l2, rel=1e-5)
    assert loss.item() == pytest.approx(l1 + l2, rel=1e-5)


def test_default_tau_is_stable_and_exact():
    # tau = 0.01: logits up to 100, exp overflows float32; logsumexp must not.
    l1, l2, _, _ = _by_hand(0.01, 1.0)  # python floats are doubles: exp(100) is fine there
    loss, parts = _call()
    assert torch.isfinite(loss)
    assert parts["loss_t2i"].item() == pytest.approx(l1, rel=1e-4)
    assert parts["loss_i2t"].item() == pytest.approx(l2, rel=1e-4)


def test_tau_gamma_lambdas_and_reduction_are_honoured():
    a, _ = _call(tau=0.5)
    b, _ = _call(tau=0.1)
    assert a.item() != pytest.approx(b.item(), rel=1e-3)
    # gamma = 0 is plain cross-entropy for the single-positive term L1.
    _, parts = _call(tau=0.5, gamma=0.0)
    img, tmpl = _unit(IMG_ANGLES), _unit(TMPL_ANGLES)
    anchors = torch.tensor([0, 2, 3])
    ce = F.cross_entropy(tmpl[anchors] @ img.T / 0.5, torch.tensor(T2I)[anchors])
    assert parts["loss_t2i"].item() == pytest.approx(ce.item(), rel=1e-5)
    # Larger gamma down-weights: (1 - s)^2 <= (1 - s) for s in (0, 1).
    g1, _ = _call(tau=0.5, gamma=1.0)
    g2, _ = _call(tau=0.5, gamma=2.0)
    assert g2.item() < g1.item()
    # lambdas weight the two terms.
    _, parts = _call(tau=0.5)
    weighted, _ = _call(tau=0.5, lambdas=(2.0, 0.5))
    assert weighted.item() == pytest.approx(2.0 * parts["loss_t2i"].item() + 0.5 * parts["loss_i2t"].item(), rel=1e-6)
    # reduction='sum' is the paper's plain sum over anchors.
    summed, parts_s = _call(tau=0.5, reduction="sum")
    assert parts_s["loss_t2i"].item() == pytest.approx(3 * parts["loss_t2i"].item(), rel=1e-6)
    assert parts_s["loss_i2t"].item() == pytest.approx(2 * parts["loss_i2t"].item(), rel=1e-6)


def test_gradients_finite_and_reach_both_sides():
    g = torch.Generator().manual_seed(0)
    img = F.normalize(torch.randn(30, 16, generator=g), dim=-1).requires_grad_(True)
    tmpl = F.normalize(torch.randn(50, 16, generator=g), dim=-1).requires_grad_(True)
    t2i = torch.randint(-1, 30, (50,), generator=g)
    i2t = torch.rand(30, 50, generator=g) < 0.05
    loss, parts = opformer_loss(img, tmpl, t2i, i2t)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(img.grad).all() and torch.isfinite(tmpl.grad).all()
    assert img.grad.abs().sum() > 0 and tmpl.grad.abs().sum() > 0
    assert 0.0 <= parts["acc_t2i"].item() <= 1.0


def test_perfect_match_gives_near_zero_loss_and_full_accuracy():
    d = torch.eye(8)
    loss, parts = opformer_loss(d, d.clone(), torch.arange(8), torch.eye(8, dtype=torch.bool))
    assert loss.item() < 1e-12
    assert parts["acc_t2i"].item() == 1.0 and parts["acc_i2t"].item() == 1.0


def test_anchor_without_negatives_has_zero_loss_and_finite_grad():
    img = F.normalize(torch.randn(3, 4), dim=-1).requires_grad_(True)
    tmpl = F.normalize(torch.randn(2, 4), dim=-1).requires_grad_(True)
    i2t = torch.tensor([[True, True], [True, False], [False, False]])  # image patch 0: every template positive
    loss, parts = opformer_loss(img, tmpl, torch.tensor([0, 1]), i2t, lambdas=(0.0, 1.0), reduction="sum")
    loss.backward()
    assert torch.isfinite(img.grad).all() and torch.isfinite(tmpl.grad).all()
    without = torch.tensor([[False, False], [True, False], [False, False]])
    only_second, _ = opformer_loss(img, tmpl, torch.tensor([0, 1]), without, lambdas=(0.0, 1.0), reduction="sum")
    assert loss.item() == pytest.approx(only_second.item(), rel=1e-6)  # the all-positive anchor adds 0


def test_no_anchors_and_bad_inputs():
    img, tmpl = _unit(IMG_ANGLES).requires_grad_(True), _unit(TMPL_ANGLES)
    loss, parts = opformer_loss(img, tmpl, torch.full((4,), -1), torch.zeros(3, 4, dtype=torch.bool))
    assert loss.item() == 0.0 and int(parts["n_t2i"]) == 0
    loss.backward()  # still part of the graph
    with pytest.raises(ValueError, match="t2i_pos"):
        opformer_loss(img, tmpl, torch.tensor([0, 1, 5, 0]), torch.zeros(3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="i2t_pos"):
        opformer_loss(img, tmpl, torch.tensor(T2I), torch.zeros(4, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="tau"):
        opformer_loss(img, tmpl, torch.tensor(T2I), torch.tensor(I2T), tau=0.0)


# ------------------------------------------------------------------------------------------------- batched loss
def _random_problem(g, n=5, p=24, q=40, d=16, pad_frac=0.3):
    img = F.normalize(torch.randn(n, p, d, generator=g), dim=-1)
    tmpl = F.normalize(torch.randn(n, q, d, generator=g), dim=-1)
    t2i = torch.randint(-1, p, (n, q), generator=g)
    i2t = torch.rand(n, p, q, generator=g) < 0.08
    keep = torch.rand(n, q, generator=g) >= pad_frac
    keep[0] = True  # a row without padding
    keep[1, : q // 2] = False  # a heavily padded one
    i2t[2] = False  # a row without L2 anchors
    t2i[3] = -1  # ... and one without L1 anchors
    i2t[4, 0] = keep[4]  # an image patch whose every kept template patch is positive: no negatives
    return img, tmpl, t2i, i2t, keep


@pytest.mark.parametrize("tau, gamma, reduction", [(0.01, 1.0, "mean"), (0.1, 2.0, "mean"), (0.5, 0.0, "sum")])
def test_batched_loss_equals_the_per_sample_reference(tau, gamma, reduction):
    from opformer_mf.estimator.training.loss import opformer_loss_batched

    g = torch.Generator().manual_seed(7)
    img, tmpl, t2i, i2t, keep = _random_problem(g)
    img.requires_grad_(True)
    tmpl.requires_grad_(True)
    loss_b, parts_b = opformer_loss_batched(img, tmpl, t2i, i2t, keep, tau=tau, gamma=gamma, lambdas=(1.0, 0.7),
                                            reduction=reduction)
    assert loss_b.shape == (5,) and all(v.shape == (5,) for v in parts_b.values())
    grads_b = torch.autograd.grad(loss_b.sum(), (img, tmpl))
    ref_losses = []
    for i in range(5):
        k = keep[i].nonzero().squeeze(1)
        loss, parts = opformer_loss(img[i], tmpl[i][k], t2i[i][k], i2t[i][:, k], tau=tau, gamma=gamma,
                                    lambdas=(1.0, 0.7), reduction=reduction)
        ref_losses.append(loss)
        assert loss_b[i].item() == pytest.approx(loss.item(), rel=1e-5, abs=1e-5), i
        for key, v in parts.items():
            assert parts_b[key][i].item() == pytest.approx(float(v), rel=1e-5, abs=1e-5), (i, key)
    grads_r = torch.autograd.grad(torch.stack(ref_losses).sum(), (img, tmpl))
    for gb, gr in zip(grads_b, grads_r):
        assert torch.isfinite(gb).all() and torch.allclose(gb, gr, atol=1e-5, rtol=1e-4)
    # Padded template patches get no gradient: they are absent from the problem.
    assert grads_b[1][~keep].abs().max() == 0
    assert parts_b["n_t2i"][3] == 0 and parts_b["loss_t2i"][3] == 0 and parts_b["n_i2t"][2] == 0


def test_batched_loss_checks_shapes():
    from opformer_mf.estimator.training.loss import opformer_loss_batched

    img, tmpl = torch.randn(2, 3, 4), torch.randn(2, 5, 4)
    with pytest.raises(ValueError, match="i2t_pos"):
        opformer_loss_batched(img, tmpl, torch.zeros(2, 5, dtype=torch.long), torch.zeros(2, 5, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="t2i_pos entries"):
        opformer_loss_batched(img, tmpl, torch.full((2, 5), 3), torch.zeros(2, 3, 5, dtype=torch.bool))


def test_batched_loss_broadcasts_targets_over_layers():
    """Targets shared by L decoder layers ([B, 1, ...]) = the same targets repeated per layer."""
    from opformer_mf.estimator.training.loss import opformer_loss_batched

    g = torch.Generator().manual_seed(3)
    img, tmpl, t2i, i2t, keep = _random_problem(g)
    img2, tmpl2 = img.reshape(5, 1, 24, 16).repeat(1, 2, 1, 1), tmpl.reshape(5, 1, 40, 16).repeat(1, 2, 1, 1)
    img2 = F.normalize(img2 + 0.1 * torch.randn(img2.shape, generator=g), dim=-1)
    shared, ps = opformer_loss_batched(img2, tmpl2, t2i[:, None], i2t[:, None], keep[:, None])
    flat, pf = opformer_loss_batched(img2.flatten(0, 1), tmpl2.flatten(0, 1), t2i.repeat_interleave(2, 0),
                                     i2t.repeat_interleave(2, 0), keep.repeat_interleave(2, 0))
    assert shared.shape == (5, 2) and torch.allclose(shared.flatten(), flat, atol=1e-6)
    assert all(torch.allclose(ps[k].flatten(), pf[k], atol=1e-6) for k in pf)
