"""Correspondence targets (estimator/supervision.py): unit cases, then a rendered crop / template pair with known
poses, where every positive must be where the template patch's 3D point projects into the crop."""

import numpy as np
import pytest
import torch

from opformer_mf.estimator.training.supervision import correspondence_targets, patch_footprint_mm, patch_points

PATCH = 14


# ------------------------------------------------------------------------------------------------------ unit
def test_patch_points_takes_the_foreground_pixel_nearest_the_centre():
    h = w = 2 * PATCH
    nocs = torch.zeros(1, h, w, 3)
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    nocs[0, ..., 0] = xx / 100.0
    nocs[0, ..., 1] = yy / 100.0
    mask = torch.zeros(1, h, w, dtype=torch.bool)
    mask[0, :PATCH, :PATCH] = True  # patch 0: full -> centre pixel (6, 6) (first of the four nearest)
    mask[0, :PATCH, PATCH + 10 :] = True  # patch 1: right 4 columns (28% < 30%) -> invalid
    mask[0, PATCH:, PATCH:] = True
    mask[0, PATCH + 6 : PATCH + 8, PATCH + 6 : PATCH + 8] = False  # patch 3: centre hole -> nearest is a neighbour
    pts, valid, frac = patch_points(nocs, mask, center=[0.0, 0.0, 0.0], radius=0.5, patch=PATCH)  # mm = nocs - 0.5
    assert valid.tolist() == [[True, False, False, True]]
    assert frac[0, 1].item() == pytest.approx(4 / 14)
    assert pts[0, 0, :2].tolist() == pytest.approx([0.06 - 0.5, 0.06 - 0.5])
    u, v = (pts[0, 3, :2] + 0.5).mul(100).round().tolist()
    assert (u, v) != (20.0, 20.0) and max(abs(u - 20.5), abs(v - 20.5)) <= 1.5 + 1e-6  # next ring around the hole
    assert pts[0, 1].abs().sum() == 0 and pts[0, 2].abs().sum() == 0


def test_targets_nearest_within_tolerance_and_validity():
    img = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0], [0.0, 50, 0]])
    img_valid = torch.tensor([True, True, False, True])
    tmpl = torch.tensor([[1.0, 0, 0], [9.0, 0, 0], [20.0, 0, 0], [0.0, 47, 0], [100.0, 0, 0]])
    tmpl_valid = torch.tensor([True, True, True, False, True])
    t2i, i2t = correspondence_targets(img, img_valid, tmpl, tmpl_valid, tol_mm=4.0)
    assert t2i.tolist() == [0, 1, -1, -1, -1]  # template 2 matches only an invalid image patch; 3 is invalid
    expect = torch.zeros(4, 5, dtype=torch.bool)
    expect[0, 0] = expect[1, 1] = True
    assert torch.equal(i2t, expect)
    t2i, i2t = correspondence_targets(img, img_valid, tmpl, tmpl_valid, tol_mm=12.0)
    assert t2i[:2].tolist() == [0, 1]  # the NEAREST image patch, although both are within 12 mm
    assert i2t[0, :2].tolist() == [True, True] and i2t[1, :2].tolist() == [True, True]  # a SET of positives
    # Batched = per element, with a tolerance per element.
    bt2i, bi2t = correspondence_targets(torch.stack([img, img]), torch.stack([img_valid] * 2), torch.stack([tmpl] * 2),
                                        torch.stack([tmpl_valid] * 2), torch.tensor([4.0, 12.0]))
    assert bt2i[1].tolist() == t2i.tolist() and torch.equal(bi2t[1], i2t)
    assert bi2t[0].sum() == 2
    with pytest.raises(ValueError, match="tol_mm"):
        correspondence_targets(img, img_valid, tmpl, tmpl_valid, tol_mm=0.0)


def test_targets_match_a_float64_reference_for_points_far_from_the_origin():
    """The distances are formed in float32 by a matmul: points 1.5 m from the origin, 1 mm apart, and NaN in invalid
    slots must give the float64 brute force's pairs."""
    g = torch.Generator().manual_seed(0)
    b, p, q = 3, 40, 120
    img = 1500.0 + 200.0 * torch.rand(b, p, 3, generator=g, dtype=torch.float64)
    tmpl = img[:, torch.randint(0, p, (q,), generator=g)] + torch.randn(b, q, 3, generator=g, dtype=torch.float64)
    iv, tv = torch.rand(b, p, generator=g) > 0.2, torch.rand(b, q, generator=g) > 0.2
    tmpl = torch.where(tv[..., None], tmpl, torch.full_like(tmpl, float("nan")))
    tol = torch.tensor([1.0, 2.0, 3.0])
    t2i, i2t = correspondence_targets(img.float(), iv, tmpl.float(), tv, tol)
    d = (img[:, :, None] - tmpl[:, None]).norm(dim=-1)  # [B, P, Q] float64
    ok = iv[:, :, None] & tv[:, None, :] & (d < tol.double()[:, None, None])
    near = (d - tol.double()[:, None, None]).abs() < 1e-3  # a pair within float32's reach of the tolerance
    assert ok.sum() > 50 and torch.equal(i2t | near, ok | near)
    best = torch.where(ok, d, torch.inf).min(1)
    ref = torch.where(torch.isfinite(best.values), best.indices, -1)
    assert torch.equal(t2i, ref)


# ------------------------------------------------------------------------------------------------- rendered pair
@pytest.fixture(scope="module")
def rendered_pair():
    from opformer_mf.geometry import crop_camera, look_at, make_K, pose_to_crop
    from opformer_mf.templates.cad import templates_from_mesh
    from opformer_mf.synthetic.procedural import make_textured_object
    from opformer_mf.templates.renderer import Renderer

    S = 112
    mesh = make_textured_object(5, kind="blob", size_mm=120.0, faces_target=3000, texture_size=128)
    occ = make_textured_object(9, kind="box", size_mm=40.0, faces_target=200, texture_size=64)
    renderer = Renderer(S, S)
    ts = templates_from_mesh(mesh, obj_id=1, level=1, size=S, renderer=renderer, progress=False)
    # Scene camera 640 x 480; the object 500 mm away, off-axis; an occluder in front of part of it.
    K = make_K(600.0, 600.0, 319.5, 239.5)
    c = mesh.bbox_center()
    T = look_at(np.array([300.0, -200.0, 250.0]), c, (0.0, 0.0, 1.0))
    T[:3, 3] += np.array([60.0, -40.0, 500.0]) - (T[:3, :3] @ c + T[:3, 3])
    p = T[:3, :3] @ c + T[:3, 3]
    uv = K @ p / p[2]
    r_px = 600.0 * mesh.bounding_radius() / p[2]
    crop = crop_camera(K, [uv[0] - r_px, uv[1] - r_px, 2 * r_px, 2 * r_px], size=S, pad=1.2)
    T_occ = np.eye(4)
    T_occ[:3, 3] = p * 0.6 + np.array([15.0, 15.0, 0.0])
    Tc = pose_to_crop(T, crop)
    out = renderer.render_scene([mesh, occ], [Tc, pose_to_crop(T_occ, crop)], crop.K)
    renderer.close()
    vis = out.instance == 0
    nocs = np.clip(ts.frame.to_nocs(out.xyz), 0, 1) * vis[..., None]
    return {"S": S, "ts": ts, "K": crop.K, "T": Tc, "nocs": nocs.astype(np.float32), "vis": vis,
            "instance": out.instance}


def test_rendered_pair_positives_lie_where_the_template_point_projects(rendered_pair):
    d = rendered_pair
    ts, S, Kc, Tc = d["ts"], d["S"], d["K"], d["T"]
    hp = S // PATCH
    # Templates: the 4 views nearest the crop's viewpoint and 4 others.
    cam = -Tc[:3, :3].T @ Tc[:3, 3] - ts.frame.center
    dirs = -np.einsum("nji,nj->ni", ts.poses[:, :3, :3], ts.poses[:, :3, 3]) - ts.frame.center
    order = np.argsort(-(dirs @ cam) / np.linalg.norm(dirs, axis=1))
    views = np.concatenate([order[:4], order[-4:]])
    ip, iv, ifrac = patch_points(torch.from_numpy(d["nocs"]), torch.from_numpy(d["vis"]), ts.frame.center,
                                 ts.frame.radius)
    tp, tv, _ = patch_points(torch.from_numpy(ts.nocs[views]), torch.from_numpy(ts.mask[views]), ts.frame.center,
                             ts.frame.radius)
    tol = 0.75 * max(patch_footprint_mm(Kc, Tc, ts.frame.center), patch_footprint_mm(ts.K[0], ts.poses[0],
                                                                                       ts.frame.center))
    t2i, i2t = correspondence_targets(ip[0], iv[0], tp.reshape(-1, 3), tv.reshape(-1), tol)
    pairs = i2t.nonzero()  # [n, 2] (image patch, template patch)
    assert len(pairs) > 100 and int((t2i >= 0).sum()) > 50
    # Project every positive's template point into the crop with the known pose: the image patch must be the patch
    # holding that projection, or one of its 8 neighbours.
    X = tp.reshape(-1, 3)[pairs[:, 1]].double().numpy()
    cam_pts = X @ Tc[:3, :3].T + Tc[:3, 3]
    uv = cam_pts @ Kc.T
    uv = uv[:, :2] / uv[:, 2:3]
    pj, pi = np.floor((uv[:, 0] + 0.5) / PATCH), np.floor((uv[:, 1] + 0.5) / PATCH)
    ii, jj = pairs[:, 0].numpy() // hp, pairs[:, 0].numpy() % hp
    near = (np.abs(pi - ii) <= 1) & (np.abs(pj - jj) <= 1)
    assert near.mean() > 0.95, near.mean()
    # The ONE t2i positive is also where the template point projects.
    q = (t2i >= 0).nonzero().squeeze(1)
    Xq = tp.reshape(-1, 3)[q].double().numpy() @ Tc[:3, :3].T + Tc[:3, 3]
    uvq = Xq @ Kc.T
    uvq = uvq[:, :2] / uvq[:, 2:3]
    pq = t2i[q].numpy()
    qi, qj = np.floor((uvq[:, 1] + 0.5) / PATCH), np.floor((uvq[:, 0] + 0.5) / PATCH)
    ok = (np.abs(qi - pq // hp) <= 1) & (np.abs(qj - pq % hp) <= 1)
    assert ok.mean() > 0.95
    # Visibility: image patches hidden by the occluder or off the object have no positive.
    occluded = torch.from_numpy(d["instance"] == 1).float().reshape(hp, PATCH, hp, PATCH).mean((1, 3)).reshape(-1)
    assert occluded.max() > 0.9  # the occluder really covers whole patches
    has_pos = i2t.any(1)
    assert not bool(has_pos[occluded > 0.75].any())
    assert not bool(has_pos[ifrac[0] < 0.3].any())
    # Template background patches are never positives.
    assert not bool(i2t[:, ~tv.reshape(-1)].any())
    # Positives come mostly from the near views (a far view sees little of the same surface).
    per_view = i2t.reshape(len(ip[0]), len(views), -1).any(-1).sum(0)
    assert per_view[:4].sum() > per_view[4:].sum()
