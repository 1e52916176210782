"""Matching (voting, neighbours, dual-softmax MNN), patch-centre geometry, template lifting and PnP."""

import logging

import numpy as np
import pytest
import torch

from opformer_mf.estimator import pnp as pnp_mod
from opformer_mf.estimator.matching import (
    MatchConfig,
    _tf32,
    match_descriptors,
    match_descriptors_batched,
    neighbour_table,
    similarity,
)
from opformer_mf.estimator.pnp import (
    PnPConfig,
    patch_centres,
    refine_on_inliers,
    solve_pnp_ransac,
    template_patch_points,
)
from opformer_mf.geometry import icosphere, make_K, rotation_angle_deg

L, D = 3, 32


def _unit(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)


def _naive(image, templates, fg, N, neighbours, test_fg, cfg):
    """Straightforward numpy reference of match_descriptors for one instance."""
    a = image.numpy().astype(np.float64)  # [L, P, d]
    t = templates.numpy().astype(np.float64)  # [L, M, d]
    P, M = a.shape[1], t.shape[1]
    Pt = M // N
    S = np.einsum("lpd,lmd->pm", a, t) / a.shape[0]
    S[:, ~fg] = -np.inf
    votes = np.zeros(N, int)
    for p in np.nonzero(test_fg)[0]:
        votes[int(np.argmax(S[p])) // Pt] += 1
    top = int(np.argmax(votes))
    kept = [top] + list(neighbours[top])
    out = set()
    for v in kept:
        cols = np.arange(v * Pt, (v + 1) * Pt)[fg[v * Pt : (v + 1) * Pt]]
        rows = np.nonzero(test_fg)[0]
        if not len(cols) or not len(rows):
            continue
        s = S[np.ix_(rows, cols)] / cfg.temperature
        r = np.exp(s - s.max(1, keepdims=True))
        r /= r.sum(1, keepdims=True)
        c = np.exp(s - s.max(0, keepdims=True))
        c /= c.sum(0, keepdims=True)
        prob = r * c
        strict, mutual, one_way = [], [], []  # (similarity, ii, jj)
        for ii in range(len(rows)):
            jj = int(np.argmax(prob[ii]))
            sim = float(S[rows[ii], cols[jj]])
            if int(np.argmax(prob[:, jj])) == ii:
                (strict if prob[ii, jj] > cfg.threshold else mutual).append((sim, ii, jj))
            else:
                one_way.append((sim, ii, jj))
        held = {jj for _, _, jj in strict + mutual}
        one_way = [(sm, ii, jj) for sm, ii, jj in one_way
                   if jj not in held and sm >= max(o[0] for o in one_way if o[2] == jj)]  # fmt: skip
        fill = sorted(mutual, reverse=True) + sorted(one_way, reverse=True)
        for _, ii, jj in strict + fill[: max(0, cfg.min_matches - len(strict))]:
            out.add((int(rows[ii]), v, int(cols[jj] - v * Pt)))
    return votes, top, kept, out


def _planted(B=2, N=12, Pt=16, P=20, seed=0, noise=0.05):
    """Random templates; test patch p of instance b copies template patch (views[b], perm[p]) plus noise."""
    g = np.random.default_rng(seed)
    templates = _unit(1, L, N * Pt, D, seed=seed)
    views = g.integers(0, N, size=B)
    image = _unit(B, L, P, D, seed=seed + 1).clone()
    truth = []
    for b in range(B):
        perm = g.permutation(Pt)[:P] if P <= Pt else g.integers(0, Pt, P)
        src = templates[0, :, views[b] * Pt + torch.as_tensor(perm)]
        image[b] = torch.nn.functional.normalize(src + noise * _unit(L, P, D, seed=seed + 10 + b), dim=-1)
        truth.append({(p, int(views[b]), int(perm[p])) for p in range(P)})
    return image, templates, views, truth


def test_similarity_is_mean_of_layer_cosines():
    a, t = _unit(2, L, 5, D, seed=1), _unit(1, L, 7, D, seed=2)
    ref = sum(a[:, l] @ t[0, l].T for l in range(L)) / L
    torch.testing.assert_close(similarity(a, t), ref)
    torch.testing.assert_close(similarity(a, t, layers=(1,)), a[:, 1] @ t[0, 1].T)


def test_planted_matches_are_found_and_agree_with_naive_reference():
    N, Pt, P = 12, 16, 12
    image, templates, views, truth = _planted(B=3, N=N, Pt=Pt, P=P)
    nb = icosphere(0).neighbours  # 12 views, 5 neighbours each
    fg = torch.ones(N * Pt, dtype=torch.bool)
    cfg = MatchConfig(min_matches=0)  # the paper's strict filter (the top-up is tested below)
    res = match_descriptors(image, templates, fg, N, nb, None, cfg)
    for b, m in enumerate(res):
        assert m.top_template == views[b]
        assert m.kept_templates == [int(views[b])] + list(nb[views[b]])
        assert int(m.votes.sum()) == P and m.num_fg_test_patches == P
        got = set(zip(m.test_patch.tolist(), m.template.tolist(), m.template_patch.tolist()))
        assert truth[b] <= got  # every planted pair survives the dual softmax
        votes, top, kept, ref = _naive(image[b], templates[0], fg.numpy(), N, nb, np.ones(P, bool), cfg)
        assert got == ref and top == m.top_template and kept == m.kept_templates
        np.testing.assert_array_equal(m.votes.numpy(), votes)
        assert (m.prob > cfg.threshold).all() and (m.sim <= 1 + 1e-5).all()


def test_batched_equals_one_by_one_and_per_instance_templates():
    N, Pt, P = 12, 16, 10
    image, templates, views, _ = _planted(B=4, N=N, Pt=Pt, P=P, seed=3)
    nb = neighbour_table(icosphere(0).neighbours)
    fg = torch.rand(N * Pt, generator=torch.Generator().manual_seed(0)) > 0.2
    test_fg = torch.rand(4, P, generator=torch.Generator().manual_seed(1)) > 0.3
    per_batch_templates = templates.expand(4, -1, -1, -1).clone()  # the decoder gives one template set per image
    tiny_chunks = MatchConfig(max_sim_elements=1)  # forces one instance per chunk
    batched = match_descriptors(image, per_batch_templates, fg, N, nb, test_fg)
    chunked = match_descriptors(image, templates, fg, N, nb, test_fg, tiny_chunks)
    for b in range(4):
        single = match_descriptors(image[b : b + 1], templates, fg, N, nb, test_fg[b : b + 1])[0]
        for m in (batched[b], chunked[b]):
            assert m.top_template == single.top_template and m.kept_templates == single.kept_templates
            torch.testing.assert_close(m.test_patch, single.test_patch)
            torch.testing.assert_close(m.template, single.template)
            torch.testing.assert_close(m.template_patch, single.template_patch)
            torch.testing.assert_close(m.votes, single.votes)


def test_batched_result_host_copy_equals_its_split():
    """The pipeline reads BatchedMatches.to_numpy (one device -> host copy); it must hold what split() gives."""
    N, Pt, P = 12, 16, 10
    image, templates, views, _ = _planted(B=4, N=N, Pt=Pt, P=P, seed=8)
    fg = torch.rand(N * Pt, generator=torch.Generator().manual_seed(2)) > 0.2
    test_fg = torch.rand(4, P, generator=torch.Generator().manual_seed(3)) > 0.3
    test_fg[2] = False  # an instance with nothing to vote
    bm = match_descriptors_batched(image, templates, fg, N, icosphere(0).neighbours, test_fg)
    assert (bm.instance[1:] >= bm.instance[:-1]).all()  # ordered by instance
    split, host = bm.split(), bm.to_numpy()
    assert len(split) == len(host) == 4
    for m, h in zip(split, host):
        for key in ("test_patch", "template", "template_patch"):
            np.testing.assert_array_equal(getattr(m, key).numpy(), h[key])
        np.testing.assert_array_equal(m.votes.numpy(), h["votes"])
        assert (m.top_template, m.kept_templates, m.num_fg_test_patches) == (h["top"], h["kept"], h["num_fg"])
    assert host[2]["top"] == -1 and host[2]["kept"] == [] and len(host[2]["test_patch"]) == 0
    assert sum(len(m) for m in split) == bm.instance.numel() > 0


def test_tf32_voting_switch_restores_the_global_precision():
    before = torch.get_float32_matmul_precision()
    with _tf32(True):
        assert torch.get_float32_matmul_precision() == "high"
    with _tf32(False):
        assert torch.get_float32_matmul_precision() == before
    assert torch.get_float32_matmul_precision() == before


def test_background_template_patches_never_vote_or_match():
    N, Pt, P = 12, 16, 12
    image, templates, views, truth = _planted(B=1, N=N, Pt=Pt, P=P, seed=5)
    fg = torch.ones(N * Pt, dtype=torch.bool)
    fg[views[0] * Pt : (views[0] + 1) * Pt] = False  # the planted view is all background
    m = match_descriptors(image, templates, fg, N, icosphere(0).neighbours, None)[0]
    assert m.top_template != views[0] and int(m.votes[views[0]]) == 0
    assert not bool((m.template == int(views[0])).any())
    assert bool(fg[m.template * Pt + m.template_patch].all())


def test_test_foreground_mask_restricts_votes_and_matches():
    N, Pt, P = 12, 16, 12
    image, templates, views, truth = _planted(B=1, N=N, Pt=Pt, P=P, seed=6)
    test_fg = torch.zeros(1, P, dtype=torch.bool)
    test_fg[0, :5] = True
    m = match_descriptors(image, templates, torch.ones(N * Pt, dtype=torch.bool), N, icosphere(0).neighbours,
                          test_fg)[0]
    assert int(m.votes.sum()) == 5 and m.num_fg_test_patches == 5
    assert set(m.test_patch.tolist()) <= set(range(5)) and len(m) >= 4
    # nothing votes: no template is selected and nothing matches
    none = match_descriptors(image, templates, torch.ones(N * Pt, dtype=torch.bool), N, icosphere(0).neighbours,
                             torch.zeros(1, P, dtype=torch.bool))[0]  # fmt: skip
    assert none.top_template == -1 and none.kept_templates == [] and len(none) == 0
    nofg = match_descriptors(image, templates, torch.zeros(N * Pt, dtype=torch.bool), N, icosphere(0).neighbours)[0]
    assert nofg.top_template == -1 and len(nofg) == 0


def test_dual_softmax_threshold_drops_ambiguous_pairs():
    # Test patch 0 equals template patches 0 and 1 exactly: row softmax splits 0.5 / 0.5, so prob ~0.5.
    N, Pt = 12, 4
    t = _unit(1, L, N * Pt, D, seed=7)
    t[0, :, 1] = t[0, :, 0]
    image = t[:, :, [0, 2]].clone()  # test patch 0 -> template patch 0 (=1), test patch 1 -> template patch 2
    fg = torch.ones(N * Pt, dtype=torch.bool)
    lo = match_descriptors(image, t, fg, N, icosphere(0).neighbours, None, MatchConfig(threshold=0.2, min_matches=0))[0]
    hi = match_descriptors(image, t, fg, N, icosphere(0).neighbours, None, MatchConfig(threshold=0.6, min_matches=0))[0]
    lo_pairs = set(zip(lo.test_patch.tolist(), lo.template.tolist(), lo.template_patch.tolist()))
    hi_pairs = set(zip(hi.test_patch.tolist(), hi.template.tolist(), hi.template_patch.tolist()))
    assert (0, 0, 0) in lo_pairs and (1, 0, 2) in lo_pairs
    assert (0, 0, 0) not in hi_pairs and (1, 0, 2) in hi_pairs
    assert float(lo.prob[(lo.test_patch == 0) & (lo.template == 0)][0]) == pytest.approx(0.5, abs=1e-3)


def test_top_up_keeps_the_best_few_pairs_when_descriptors_are_unsure():
    """A flat dual softmax (noisy descriptors at a high temperature): the threshold then keeps nothing, the top-up
    keeps min_matches per kept template, mutual pairs first, and equals the numpy reference of the rule."""
    N, Pt, P = 12, 16, 24
    image, templates, views, truth = _planted(B=2, N=N, Pt=Pt, P=P, seed=4, noise=1.0)
    nb = icosphere(0).neighbours
    fg = torch.ones(N * Pt, dtype=torch.bool)
    strict = match_descriptors(image, templates, fg, N, nb, None, MatchConfig(temperature=0.5, min_matches=0))
    mutual = match_descriptors(image, templates, fg, N, nb, None, MatchConfig(temperature=0.5, threshold=0.0,
                                                                              min_matches=0))  # fmt: skip
    cfg = MatchConfig(temperature=0.5, min_matches=12)
    bm = match_descriptors_batched(image, templates, fg, N, nb, None, cfg)
    # some template has fewer than 12 mutual pairs, so the one-way tier is exercised too
    assert min(int((mu.template == v).sum()) for mu in mutual for v in mu.kept_templates) < 12
    for b, (m, h, st) in enumerate(zip(bm.split(), bm.to_numpy(), strict)):
        got = set(zip(m.test_patch.tolist(), m.template.tolist(), m.template_patch.tolist()))
        _, _, kept, ref = _naive(image[b], templates[0], fg.numpy(), N, nb, np.ones(P, bool), cfg)
        assert got == ref and m.kept_templates == kept
        assert len(st) == 0  # starved without the top-up
        for v in m.kept_templates:
            pairs = m.template_patch[m.template == v]
            assert len(pairs.unique()) == len(pairs)  # one test patch per template patch
            # at least every mutual pair up to 12, at most 12 (one-way pairs fill in where template patches are free)
            assert min(12, int((mutual[b].template == v).sum())) <= len(pairs) <= 12
        assert m.relaxed is not None and int(m.relaxed.sum()) == len(m) - len(st)
        np.testing.assert_array_equal(h["relaxed"], m.relaxed.numpy())
        # the pairs the strict filter keeps are kept as they were, never flagged
        strict_pairs = set(zip(st.test_patch.tolist(), st.template.tolist(), st.template_patch.tolist()))
        assert strict_pairs <= got
    with pytest.raises(ValueError, match="min_matches"):
        MatchConfig(min_matches=-1)


def test_top_up_leaves_confident_matches_alone():
    """Clean planted matches: every planted pair passes the threshold; the top-up only touches the starved neighbour
    templates (no planted pair there) and never the top template."""
    N, Pt, P = 12, 16, 12
    image, templates, views, truth = _planted(B=2, N=N, Pt=Pt, P=P, seed=5)
    nb = icosphere(0).neighbours
    fg = torch.ones(N * Pt, dtype=torch.bool)
    strict = match_descriptors(image, templates, fg, N, nb, None, MatchConfig(min_matches=0))
    loose = match_descriptors(image, templates, fg, N, nb, None, MatchConfig(min_matches=8))
    for b, (st, lo) in enumerate(zip(strict, loose)):
        top = int(views[b])
        assert lo.top_template == st.top_template == top
        torch.testing.assert_close(lo.for_template(top)[0], st.for_template(top)[0])
        assert not lo.relaxed[lo.template == top].any()
        assert len(lo) > len(st)  # neighbours got their best few


def test_neighbour_table_and_kept_templates_at_degree_5_and_6():
    ico = icosphere(1)
    table = neighbour_table(ico.neighbours)
    assert table.shape == (42, 6)
    assert (table[:12, 5] == -1).all() and (table[12:] >= 0).all()
    Pt, P = 4, 4
    t = _unit(1, L, 42 * Pt, D, seed=8)
    fg = torch.ones(42 * Pt, dtype=torch.bool)
    for v, deg in ((3, 5), (20, 6)):
        m = match_descriptors(t[:, :, v * Pt : (v + 1) * Pt], t, fg, 42, table, None)[0]
        assert m.top_template == v and len(m.kept_templates) == 1 + deg
        assert m.kept_templates[1:] == list(ico.neighbours[v])
        assert len(match_descriptors(t[:, :, v * Pt : (v + 1) * Pt], t, fg, 42, table, None,
                                     MatchConfig(use_neighbours=False))[0].kept_templates) == 1  # fmt: skip


def test_match_input_validation():
    t = _unit(1, L, 12 * 4, D)
    with pytest.raises(ValueError, match="whole number"):
        match_descriptors(_unit(1, L, 4, D), t, torch.ones(48, dtype=torch.bool), 5, [[]] * 5)
    with pytest.raises(ValueError, match="template_fg"):
        match_descriptors(_unit(1, L, 4, D), t, torch.ones(40, dtype=torch.bool), 12, icosphere(0).neighbours)
    with pytest.raises(ValueError, match="do not fit"):
        match_descriptors(_unit(1, L, 4, D + 1), t, torch.ones(48, dtype=torch.bool), 12, icosphere(0).neighbours)


# ------------------------------------------------------------------------------------------------------ geometry
def test_patch_centres_are_the_mean_of_the_patch_pixels():
    c = patch_centres((2, 3), 14)
    np.testing.assert_array_equal(c[0], [6.5, 6.5])
    np.testing.assert_array_equal(c[1], [20.5, 6.5])  # row-major: (i=0, j=1) -> u = 14 + 6.5
    np.testing.assert_array_equal(c[3], [6.5, 20.5])  # (i=1, j=0)
    # Under OpenCV centres the patch (i, j) is pixels 14i..14i+13 x 14j..14j+13: its centre is their mean.
    v, u = np.mgrid[14:28, 28:42]
    np.testing.assert_allclose(c[5], [u.mean(), v.mean()])
    np.testing.assert_array_equal(patch_centres((1, 1), 7)[0], [3.0, 3.0])


def test_template_patch_points_are_the_surface_point_at_the_patch_centre():
    """Lifting must give the surface point on the ray of (14 j + 6.5, 14 i + 6.5).

    Reference: render with K shifted by half a pixel, so pixel (14 j + 6, 14 i + 6) of that render IS the ray of
    the patch centre, and the renderer's exact per-pixel object coordinates are the truth. A half-pixel error in the
    lifting convention is ~0.6 mm here, against a median error of ~0.01 mm.
    """
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer

    mesh = make_textured_object(1)
    ts = templates_from_mesh(mesh, level=0, size=112, progress=False)
    pts, valid = template_patch_points(ts.depth, ts.K, ts.poses, 14, 0.1 * ts.frame.radius)
    assert pts.shape == (12, 64, 3) and valid.sum() > 200
    idx = np.arange(8) * 14 + 6
    with Renderer(112, 112) as r:
        errs = {}
        for shift in (0.5, 1.0):  # 0.5: the right centre; 1.0: the wrong one (14 j + 7), to show the test bites
            K2 = ts.K[0].copy()
            K2[0, 2] -= shift
            K2[1, 2] -= shift
            out = r.render(mesh, K2, ts.poses)
            gt = out.xyz[:, idx[:, None], idx[None, :]].reshape(12, -1, 3)
            ok = valid & out.mask[:, idx[:, None], idx[None, :]].reshape(12, -1)
            assert ok.sum() > 0.95 * valid.sum()
            errs[shift] = np.linalg.norm(pts[ok] - gt[ok], axis=1)
    assert np.median(errs[0.5]) < 0.03 and np.percentile(errs[0.5], 90) < 0.1
    assert np.median(errs[1.0]) > 0.3
    # Invalid points: no depth at one of the four centre pixels.
    depth = ts.depth.copy()
    depth[0, 6, 7] = 0.0
    _, v2 = template_patch_points(depth, ts.K, ts.poses, 14)
    assert not v2[0, 0] and (pts[~valid] == 0).all()


# ------------------------------------------------------------------------------------------------------ PnP
def _scene(n=200, seed=0, outliers=0):
    rng = np.random.default_rng(seed)
    K = make_K(500.0, 500.0, 209.5, 209.5)
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=seed).as_matrix()
    t = np.array([10.0, -5.0, 600.0])
    X = rng.uniform(-50, 50, size=(n, 3))
    cam = X @ R.T + t
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    if outliers:
        uv[:outliers] += rng.uniform(60, 150, size=(outliers, 2)) * rng.choice([-1, 1], size=(outliers, 2))
    return X, uv, K, R, t


def test_pnp_exact_and_with_outliers():
    X, uv, K, R, t = _scene()
    r = solve_pnp_ransac(X, uv, K)
    assert r.success and r.num_inliers == 200
    assert rotation_angle_deg(r.R, R) < 1e-6 and np.linalg.norm(r.t - t) < 1e-6
    X, uv, K, R, t = _scene(seed=1, outliers=80)
    r = solve_pnp_ransac(X, uv, K)
    assert r.success and rotation_angle_deg(r.R, R) < 1e-6 and np.linalg.norm(r.t - t) < 1e-5
    assert set(range(80, 200)) <= set(r.inliers.tolist()) and r.mean_error_px < 1e-6
    # LM polish from a perturbed pose returns to the truth
    R2, t2, inl, err = refine_on_inliers(X, uv, K, R @ _small_rot(0.3), t + [1, -1, 3], threshold=14.0)
    assert rotation_angle_deg(R2, R) < 1e-6 and np.linalg.norm(t2 - t) < 1e-5 and len(inl) == 120


def _small_rot(deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.array([0.6, 0.0, 0.8])).as_matrix()


def test_pnp_failures_are_results_not_exceptions():
    X, uv, K, _, _ = _scene(n=3)
    r = solve_pnp_ransac(X, uv, K)
    assert not r.success and "3 correspondences" in r.reason
    r = solve_pnp_ransac(np.zeros((10, 3)), np.random.default_rng(0).uniform(0, 400, (10, 2)), K)
    assert not r.success and r.reason
    X, uv, K, _, _ = _scene(n=10)
    uv[3] = np.nan
    assert "non-finite" in solve_pnp_ransac(X, uv, K).reason
    with pytest.raises(ValueError):
        solve_pnp_ransac(X, uv[:5], K)


def test_pnp_uses_sqpnp_and_falls_back_to_epnp(monkeypatch, caplog):
    import cv2

    assert hasattr(cv2, "SOLVEPNP_SQPNP") and pnp_mod.pnp_flag() == cv2.SOLVEPNP_SQPNP
    calls = []
    real = cv2.solvePnPRansac

    def spy(*a, **kw):
        calls.append(kw.get("flags"))
        return real(*a, **kw)

    monkeypatch.setattr(cv2, "solvePnPRansac", spy)
    X, uv, K, R, _ = _scene()
    solve_pnp_ransac(X, uv, K, PnPConfig())
    assert calls == [cv2.SOLVEPNP_SQPNP]

    class NoSQPnP:  # an OpenCV without SOLVEPNP_SQPNP
        SOLVEPNP_EPNP = cv2.SOLVEPNP_EPNP
        __version__ = "old"

    monkeypatch.setitem(__import__("sys").modules, "cv2", NoSQPnP)
    monkeypatch.setattr(pnp_mod, "_warned_no_sqpnp", False)
    with caplog.at_level(logging.WARNING):
        assert pnp_mod.pnp_flag() == cv2.SOLVEPNP_EPNP
    assert "SOLVEPNP_SQPNP" in caplog.text


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA only")
def test_matching_on_cuda_equals_cpu():
    N, Pt, P = 12, 16, 12
    image, templates, views, _ = _planted(B=3, N=N, Pt=Pt, P=P, seed=9)
    fg = torch.ones(N * Pt, dtype=torch.bool)
    nb = icosphere(0).neighbours
    cpu = match_descriptors(image, templates, fg, N, nb)
    for tf32 in (True, False):  # TF32 voting (the CUDA default) and strict float32
        gpu = match_descriptors(image.cuda(), templates.cuda(), fg.cuda(), N, nb, None, MatchConfig(vote_tf32=tf32))
        for a, b in zip(cpu, gpu):
            assert a.top_template == b.top_template and a.kept_templates == b.kept_templates
            torch.testing.assert_close(a.test_patch, b.test_patch.cpu())
            torch.testing.assert_close(a.template_patch, b.template_patch.cpu())


def test_tf32_split_is_exact_and_its_three_products_keep_float32_accuracy():
    """split_tf32: hi carries TF32's 10 mantissa bits (the rest zero), hi + lo == x bit for bit; the 3-product
    similarity the CUDA dual softmax uses is float32-accurate (here in float32 on the CPU; TF32 rounds only lo)."""
    from opformer_mf.estimator.matching import _bmm_nt_3xtf32, split_tf32

    g = torch.Generator().manual_seed(0)
    x = torch.nn.functional.normalize(torch.randn(3, 50, 96, generator=g), dim=-1)
    hi, lo = split_tf32(x)
    assert torch.equal(hi + lo, x)
    assert (hi.view(torch.int32) & 8191).eq(0).all()
    assert lo.abs().max() <= 2.0**-10 * x.abs().max()
    y = torch.nn.functional.normalize(torch.randn(3, 70, 96, generator=g), dim=-1)
    ref = torch.bmm(x.double(), y.double().transpose(1, 2))
    torch.testing.assert_close(_bmm_nt_3xtf32(x, y).double(), ref, rtol=0, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA")
def test_cuda_3xtf32_dual_softmax_matches_strict_float32():
    from opformer_mf.estimator.matching import _bmm_nt_3xtf32

    g = torch.Generator().manual_seed(1)
    x = torch.nn.functional.normalize(torch.randn(4, 300, 1728, generator=g), dim=-1).cuda()
    y = torch.nn.functional.normalize(torch.randn(4, 900, 1728, generator=g), dim=-1).cuda()
    ref = torch.bmm(x.double(), y.double().transpose(1, 2))
    err = (_bmm_nt_3xtf32(x, y).double() - ref).abs().max().item()
    assert err < 2e-6, err  # plain TF32 would be ~1e-4
