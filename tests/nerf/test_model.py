"""NerfModel: mm / OpenCV conventions of render(), estimate_object_frame() and save/load, on an analytic field."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from opformer_mf.geometry import look_at, make_K
from opformer_mf.nerf import NerfConfig, NerfModel
from opformer_mf.nocs import ObjectFrame

FRAME = ObjectFrame(center=np.array([10.0, -5.0, 3.0]), radius=50.0)
SPHERE_C = np.array([0.1, 0.05, -0.08])  # normalised frame
SPHERE_R = 0.6


class AnalyticSphere(nn.Module):
    """A solid sphere (normalised frame) of high density with colour = position, plus a small far floater."""

    def __init__(self, floater: bool = False) -> None:
        super().__init__()
        self.register_buffer("c", torch.tensor(SPHERE_C, dtype=torch.float32))
        self.floater = floater

    def density(self, x):
        inside = (x - self.c).norm(dim=-1) < SPHERE_R
        if self.floater:
            inside |= (x - torch.tensor([0.85, 0.85, 0.85])).norm(dim=-1) < 0.06
        return torch.where(inside, 5e3, 0.0)

    def forward(self, x, d):
        return self.density(x), (x * 0.5 + 0.5).clamp(0, 1)


def make_model(floater=False) -> NerfModel:
    cfg = NerfConfig.preset("tiny", render_steps=512, frame_resolution=64, device="cpu")
    model = NerfModel(cfg, FRAME)
    model.field = AnalyticSphere(floater)
    return model


def sphere_mm():
    return FRAME.center + FRAME.radius * SPHERE_C, FRAME.radius * SPHERE_R


def test_render_depth_and_xyz_are_mm_opencv():
    model = make_model()
    c_mm, r_mm = sphere_mm()
    W, H = 48, 40
    K = make_K(60.0, 62.0, 23.0, 19.5)
    T = look_at(c_mm + np.array([150.0, -90.0, 60.0]), c_mm + np.array([3.0, 2.0, -1.0]))
    out = model.render(K, T, W, H)
    assert out["rgb"].shape == (H, W, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (H, W) and out["xyz"].shape == (H, W, 3)
    # analytic: ray K^-1 [u, v, 1] (OpenCV pixel centres) against the sphere, in camera coordinates (mm)
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    d = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
    cc = T[:3, :3] @ c_mm + T[:3, 3]
    a = (d * d).sum(-1)
    b = -2 * (d @ cc)
    disc = b * b - 4 * a * ((cc * cc).sum() - r_mm**2)
    hit = disc > 0
    z = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)  # d has z = 1, so s = camera z
    step_mm = model.config.step_size * FRAME.radius
    sure = disc > 0.05 * disc.max()
    assert sure.sum() > 100 and (~hit).sum() > 100
    assert out["mask"][sure].all() and not out["mask"][~hit].any()
    assert np.abs(out["depth"][sure] - z[sure]).max() <= step_mm
    assert np.abs(out["depth_median"][sure] - z[sure]).max() <= step_mm
    assert np.all(out["depth"][~hit] == 0)
    # xyz: object coordinates (mm) of the depth point: on the sphere, and projecting back to its own pixel
    p = out["xyz"][sure]
    assert np.abs(np.linalg.norm(p - c_mm, axis=1) - r_mm).max() <= step_mm
    pc = p @ T[:3, :3].T + T[:3, 3]
    uv = (pc @ K.T)[:, :2] / pc[:, 2:]
    np.testing.assert_allclose(uv, np.stack([uu[sure], vv[sure]], -1), atol=0.02)
    np.testing.assert_allclose(pc[:, 2], out["depth"][sure], rtol=1e-4)
    # colour over the background
    white = model.render(K, T, W, H, background=(1.0, 1.0, 1.0))
    assert np.all(white["rgb"][~hit] == 255) and np.all(out["rgb"][~hit] == 0)


def test_estimate_object_frame_ignores_floaters():
    c_mm, r_mm = sphere_mm()
    for floater in (False, True):
        f = make_model(floater).estimate_object_frame(resolution=64)
        cell = 2.0 / 64 * FRAME.radius
        assert np.abs(f.center - c_mm).max() <= cell
        assert r_mm - cell <= f.radius <= r_mm + 1.5 * cell


def test_save_load_roundtrip(tmp_path):
    cfg = NerfConfig.preset("tiny", n_levels=2, log2_hashmap_size=8, device="cpu")
    model = NerfModel(cfg, FRAME)
    with torch.no_grad():
        model.field.encoding.params.normal_()
        model.grid.binary[:2] = False
    model.save(tmp_path / "m.pt")
    back = NerfModel.load(tmp_path / "m.pt", device="cpu")
    assert back.frame.radius == FRAME.radius and np.allclose(back.frame.center, FRAME.center)
    for k, v in model.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k
    with pytest.raises(FileNotFoundError):
        NerfModel.load(tmp_path / "missing.pt")
    torch.save({"format": "something-else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not an opformer-mf NeRF"):
        NerfModel.load(tmp_path / "bad.pt", device="cpu")


def test_render_tensors_of_a_stack_is_each_view_rendered_alone():
    """Views marched together (rays of several views in one chunk, a K per view or one for all) give what each
    view gives alone; K and poses that do not pair up are refused."""
    model = make_model()
    c_mm, _ = sphere_mm()
    W, H = 20, 16
    Ks = np.stack([make_K(30.0, 31.0, 9.5, 7.5), make_K(26.0, 26.0, 10.0, 8.0), make_K(33.0, 32.0, 9.0, 8.5)])
    Ts = np.stack([look_at(c_mm + off, c_mm) for off in ([150.0, -90.0, 60.0], [-80, 140, 30], [20, 30, -170])])
    stack = model.render_tensors(Ks, Ts, W, H, chunk_rays=700, surface="median")
    assert stack["rgb"].shape == (3, H, W, 3) and stack["depth"].shape == (3, H, W)
    for i in range(3):
        one = model.render_tensors(Ks[i], Ts[i], W, H, surface="median")
        assert one["depth"].shape == (H, W) and one["mask"].any()
        for k in ("rgb", "mask", "depth", "xyz"):
            torch.testing.assert_close(stack[k][i], one[k], atol=1e-4, rtol=1e-5, msg=k)
    shared = model.render_tensors(Ks[1], Ts, W, H)
    torch.testing.assert_close(shared["depth"][1], model.render_tensors(Ks[1], Ts[1], W, H)["depth"])
    with pytest.raises(ValueError, match="3 poses but K"):
        model.render_tensors(Ks[:2], Ts, W, H)


def test_templates_from_nerf_match_per_view_renders():
    """The template writer's device-side NOCS / masking equals the definition on render()'s host arrays (of the
    templates' surface, the median termination depth)."""
    from opformer_mf.templates.from_nerf import templates_from_nerf

    model = make_model()
    c_mm, r_mm = sphere_mm()
    frame = ObjectFrame(center=c_mm, radius=r_mm * 1.05)
    ts = templates_from_nerf(model, level=0, size=28, frame=frame, progress=False)
    assert len(ts) == 12 and ts.mask.any(axis=(1, 2)).all()
    for i in (0, 5, 11):
        r = model.render(ts.K[i], ts.poses[i], 28, 28, surface="median")
        np.testing.assert_array_equal(r["depth"], r["depth_median"])
        m = r["depth"] > 0
        np.testing.assert_array_equal(ts.mask[i], m)
        np.testing.assert_array_equal(ts.depth[i], r["depth"])
        np.testing.assert_array_equal(ts.rgb[i], r["rgb"] * m[..., None])
        want = np.clip(frame.to_nocs(r["xyz"]), 0, 1) * m[..., None]
        np.testing.assert_allclose(ts.nocs[i], want, atol=1e-6)
        assert ts.nocs[i][~m].max() == 0 and 0.0 < ts.nocs[i][m].min() and ts.nocs[i][m].max() < 1.0


def test_templates_go_on_with_smaller_stacks_when_the_device_runs_out_of_memory(monkeypatch, caplog):
    """A stack of views that does not fit is rendered again in halves (down to one view a call), with a warning;
    the templates are the ones a run with enough memory writes."""
    from opformer_mf.templates.from_nerf import templates_from_nerf, views_per_call

    model = make_model()
    c_mm, r_mm = sphere_mm()
    frame = ObjectFrame(center=c_mm, radius=r_mm * 1.05)
    want = templates_from_nerf(model, level=0, size=28, frame=frame, progress=False)
    assert views_per_call(model, 28, 28) >= 4
    real, calls = model.render_tensors, []

    def small_device(K, T, *a, **kw):
        calls.append(len(T))
        if len(T) > 2:
            raise torch.OutOfMemoryError("CUDA out of memory (simulated)")
        return real(K, T, *a, **kw)

    monkeypatch.setattr(model, "render_tensors", small_device)
    got = templates_from_nerf(model, level=0, size=28, frame=frame, progress=False)
    np.testing.assert_array_equal(got.depth, want.depth)
    np.testing.assert_array_equal(got.rgb, want.rgb)
    assert max(calls[-3:]) <= 2 and sum(c for c in calls if c <= 2) == 12
    assert "out of device memory" in caplog.text


def test_object_frame_check_warns_on_few_steps_and_a_radius_far_from_the_hull():
    from opformer_mf.nerf import NerfConfig, NerfModel
    from opformer_mf.nocs import ObjectFrame

    cfg = NerfConfig.preset("tiny", device="cpu")
    model = NerfModel(cfg, ObjectFrame(center=np.zeros(3), radius=55.0))  # hull radius 55 / 1.1 = 50 mm
    model.train_stats = {"steps": 1000}
    assert model.check_object_frame(ObjectFrame(center=np.zeros(3), radius=46.0)) == []
    w = model.check_object_frame(ObjectFrame(center=np.zeros(3), radius=20.0))
    assert len(w) == 1 and "0.40 x the visual hull's" in w[0]
    model.train_stats = {"steps": 90}
    assert any("only 90 steps" in x for x in model.check_object_frame(ObjectFrame(center=np.zeros(3), radius=46.0)))
