"""Trainer: input validation before any work, visual-hull frame, checkpoint save / exact resume."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from nerf_synthetic import CENTER, RADII, make_views
from opformer_mf.files import DataError
from opformer_mf.nerf import NerfConfig, NerfModel, ViewsError, train_nerf, validate_views
from opformer_mf.nerf.trainer import latest_checkpoint
from opformer_mf.nerf.visual_hull import work_frame_and_hull


@pytest.fixture(scope="module")
def views():
    return make_views(12, 32)


def micro_config(**kw) -> NerfConfig:
    base = dict(
        steps=8, n_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32.0, hidden_dim=16,
        occ_resolution=16, render_steps=64, target_samples=2048, init_rays=256, min_rays=64, max_rays=512,
        occ_update_every=2, occ_warmup_steps=4, lr_warmup_steps=0, lr_final_factor=1.0, checkpoint_every=4,
        log_every=2, frame_resolution=16, device="cpu", min_steps=0,
    )  # fmt: skip
    base.update(kw)
    return NerfConfig.preset("tiny", **base)


def _mutated(views, **changes):
    v = SimpleNamespace(**{k: copy.deepcopy(getattr(views, k))
                           for k in ("images", "masks", "K", "T_cam_from_obj", "names")})  # fmt: skip
    for k, f in changes.items():
        setattr(v, k, f(getattr(v, k)))
    return v


def _set(arr, i, value):
    arr[i] = value
    return arr


BAD = {
    "count mismatch": (dict(masks=lambda m: m[:-1]), "12 images but 11 masks"),
    "pose count": (dict(T_cam_from_obj=lambda t: t[:-2]), "12 images but 10 poses"),
    "nan pose": (dict(T_cam_from_obj=lambda t: _set(t, 3, np.full((4, 4), np.nan))), "synthetic/003.*NaN"),
    "non-rotation": (dict(T_cam_from_obj=lambda t: _set(t, 2, np.diag([1.1, 1.0, 1.0, 1.0]) @ t[2])),
                     "synthetic/002.*orthonormal"),
    "reflection": (dict(T_cam_from_obj=lambda t: _set(t, 2, np.diag([-1.0, 1.0, 1.0, 1.0]) @ t[2])), "det"),
    "empty mask": (dict(masks=lambda m: _set(m, 5, np.zeros_like(m[5]))), "synthetic/005: mask is empty"),
    "all foreground": (dict(masks=lambda m: _set(m, 1, np.ones_like(m[1]))), "synthetic/001: mask covers 100"),
    "mask dtype": (dict(masks=lambda m: m.astype(np.uint8)), "mask must be bool"),
    "metres": (dict(T_cam_from_obj=lambda t: _metres(t)), "metres"),
    "nan K": (dict(K=lambda k: _set(k, 0, np.full((3, 3), np.nan))), "synthetic/000: K"),
    "single K, sizes differ": (dict(images=lambda im: [im[0][:30]] + list(im[1:]),
                                    masks=lambda m: [m[0][:30]] + list(m[1:]), K=lambda k: k[0]),
                               "differ in size.*one K per view"),
}  # fmt: skip


def _metres(t):
    t = t.copy()
    t[:, :3, 3] *= 1e-3
    return t


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_rejected_before_training(views, case, tmp_path):
    changes, msg = BAD[case]
    bad = _mutated(views, **changes)
    with pytest.raises(ViewsError, match=msg):
        validate_views(bad)
    out = tmp_path / "run"
    with pytest.raises(ViewsError, match=msg):
        train_nerf(bad, micro_config(), out_dir=out, progress=False)
    assert not out.exists()  # failed before any work
    assert issubclass(ViewsError, ValueError) and issubclass(ViewsError, DataError)


def test_differing_sizes_with_per_view_K_are_fine(views):
    ok = _mutated(views, images=lambda im: [im[0][:30]] + list(im[1:]), masks=lambda m: [m[0][:30]] + list(m[1:]))
    validate_views(ok)


def test_inconsistent_masks_fail_in_hull(views):
    bad = _mutated(views)
    for i in range(0, 12, 2):  # half the views show a blob in the corner: the hull must come out empty or bad
        m = np.zeros_like(bad.masks[i])
        m[:4, :4] = True
        bad.masks[i] = m
    with pytest.raises(DataError, match="hull|behind|triangulate"):
        train_nerf(bad, micro_config(), progress=False)


def test_visual_hull_frame_contains_object(views):
    frame, hull = work_frame_and_hull(list(views.masks), views.K, views.T_cam_from_obj, views.names, 32,
                                      torch.device("cpu"))  # fmt: skip
    assert np.abs(frame.center - CENTER).max() < 6.0
    assert RADII.max() <= frame.radius <= RADII.max() * 1.1 * 1.35
    # every true surface point lies in a hull cell (the carving is conservative)
    pts = views.xyz[views.masks]
    x = (pts - frame.center) / frame.radius
    assert np.abs(x).max() < 1.0
    ijk = np.floor((x + 1) / 2 * 32).astype(int)
    assert hull.numpy()[ijk[:, 0], ijk[:, 1], ijk[:, 2]].all()
    assert hull.float().mean() < 0.4  # and it carves most of the box


def _params(model):
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_checkpoint_resume_is_exact(views, tmp_path):
    cfg = micro_config()
    straight = train_nerf(views, cfg, out_dir=tmp_path / "a", progress=False)
    assert latest_checkpoint(tmp_path / "a").name == "step_0000008.pt"
    assert (tmp_path / "a" / "nerf.pt").is_file()

    first = train_nerf(views, micro_config(steps=4), out_dir=tmp_path / "b", progress=False)
    ck = torch.load(latest_checkpoint(tmp_path / "b"), weights_only=True)
    assert ck["step"] == 4
    restored = NerfModel.from_payload(ck)
    for k, v in _params(first).items():
        assert torch.equal(restored.state_dict()[k], v), k
    resumed = train_nerf(views, cfg, out_dir=tmp_path / "b", progress=False)
    assert latest_checkpoint(tmp_path / "b").name == "step_0000008.pt"
    assert torch.load(latest_checkpoint(tmp_path / "b"), weights_only=True)["step"] == 8
    a, b = _params(straight), _params(resumed)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6, msg=k)
    assert not torch.equal(_params(first)["field.encoding.params"], b["field.encoding.params"])  # it did train on

    # a finished run resumes to itself; the saved model loads back identically
    again = train_nerf(views, cfg, out_dir=tmp_path / "b", progress=False)
    for k, v in _params(again).items():
        assert torch.equal(v, b[k])
    loaded = NerfModel.load(tmp_path / "b" / "nerf.pt", device="cpu")
    for k, v in _params(loaded).items():
        assert torch.equal(v, b[k])


def test_resume_refuses_changed_model_or_views(views, tmp_path):
    train_nerf(views, micro_config(steps=4), out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="n_levels"):
        train_nerf(views, micro_config(steps=6, n_levels=3), out_dir=tmp_path, progress=False)
    other = _mutated(views, images=lambda im: im[:, :, ::-1].copy())
    with pytest.raises(ValueError, match="different views"):
        train_nerf(other, micro_config(steps=6), out_dir=tmp_path, progress=False)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("backend,sampler", [("torch", "torch"), ("auto", "torch"), ("auto", "auto")])
def test_cuda_training_smoke(views, backend, sampler):
    """fp16 autocast + grad scaling + fused Adam on CUDA with each hash-grid / sampler path: trains, renders."""
    from opformer_mf.nerf.sampling import nerfacc_status

    if sampler == "auto" and not nerfacc_status("cuda")[0]:
        pytest.skip(nerfacc_status("cuda")[1])
    cfg = micro_config(steps=60, device="cuda", hashgrid_backend=backend, sampler=sampler, n_levels=8,
                       log2_hashmap_size=14, max_resolution=128.0, occ_resolution=32)  # fmt: skip
    model = train_nerf(views, cfg, progress=False)
    out = model.render(views.K[0], views.T_cam_from_obj[0], 32, 32)
    assert np.isfinite(out["rgb_float"]).all() and np.isfinite(out["depth"]).all()
    iou = (out["mask"] & views.masks[0]).sum() / max((out["mask"] | views.masks[0]).sum(), 1)
    assert iou > 0.5, iou
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_training_with_camera_refinement_and_a_budget(views):
    """The CUDA-graph step with the corrected rays inside, the warm-up before the clock, min_steps under a budget."""
    cfg = micro_config(steps=10**6, device="cuda", n_levels=8, log2_hashmap_size=14, max_resolution=128.0,
                       occ_resolution=32, camera_opt="on", max_seconds=1.0, min_steps=40)  # fmt: skip
    model = train_nerf(views, cfg, progress=False)
    st = model.train_stats
    assert st["graph_failed"] is None and st["graph_replays"] > 0 and st["steps"] >= 40
    assert st["stage_seconds"]["compile"] > 0 and st["seconds"] < 3.0
    ref = model.camera_refinement
    assert ref is not None and np.isfinite(ref.T_cam_from_obj).all() and ref.report["views"] == len(views.K)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_config_presets_and_round_trip():
    for name in ("fast", "default", "quality", "tiny", "cpu"):
        cfg = NerfConfig.preset(name)
        assert cfg.preset_name == name
        assert NerfConfig.from_dict(cfg.to_dict()) == cfg
    d = NerfConfig().to_dict()
    assert all(isinstance(v, (int, float, str, bool, list, dict, type(None))) for v in d.values())  # weights_only-safe
    with pytest.raises(ValueError, match="unknown preset"):
        NerfConfig.preset("ludicrous")
    with pytest.raises(ValueError, match="sampler"):
        NerfConfig(sampler="magic")


def test_lr_schedule_holds_then_decays():
    """Constant (after warm-up) until lr_decay_start of the run, then exponential to lr_final_factor, on steps or on
    the time budget's clock, whichever is further."""
    from opformer_mf.nerf.trainer import _lr_lambda

    cfg = NerfConfig(steps=1000, lr_warmup_steps=10, lr_final_factor=0.01, lr_decay_start=0.6)
    f = _lr_lambda(cfg, {"frac": 0.0})
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(300) == pytest.approx(1.0) and f(600) == pytest.approx(1.0)
    assert f(800) == pytest.approx(0.1)  # half-way through the decay: sqrt(0.01)
    assert f(1000) == pytest.approx(0.01) and f(5000) == pytest.approx(0.01)
    clock = {"frac": 0.8}  # a time budget 80% spent at step 100
    assert _lr_lambda(cfg, clock)(100) == pytest.approx(0.1)
    old = _lr_lambda(NerfConfig(steps=1000, lr_warmup_steps=0, lr_final_factor=0.01, lr_decay_start=0.0), None)
    assert old(500) == pytest.approx(0.1)  # lr_decay_start = 0: decay over the whole run
    with pytest.raises(ValueError, match="lr_decay_start"):
        NerfConfig(lr_decay_start=1.0)


class FakeClock:
    """Stands in for the trainer's clock: every reading advances by ``tick`` seconds (deterministic budgets)."""

    def __init__(self, tick: float) -> None:
        self.t = 0.0
        self.tick = tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t


def test_time_budget_stops_writes_checkpoint_and_resumes(views, tmp_path, monkeypatch):
    import opformer_mf.nerf.trainer as trainer

    monkeypatch.setattr(trainer, "_clock", FakeClock(0.1))
    cfg = micro_config(steps=100_000, max_seconds=3.0, lr_final_factor=0.1, checkpoint_every=0)
    model = train_nerf(views, cfg, out_dir=tmp_path, progress=False)
    st = model.train_stats
    assert st["stopped_by"] == "time" and 0 < st["steps"] < 100 and st["samples"] > 0
    assert 3.0 <= st["seconds"] < 3.5
    ck_path = latest_checkpoint(tmp_path)
    assert ck_path.name == f"step_{st['steps']:07d}.pt" and (tmp_path / "nerf.pt").is_file()
    ck = torch.load(ck_path, weights_only=True)
    assert ck["trainer"]["elapsed_s"] >= 3.0
    # the lr decay followed the clock: a run stopped by time ends near lr * lr_final_factor (its step fraction is
    # ~0.001, which alone would leave the lr at ~lr)
    assert cfg.lr * cfg.lr_final_factor <= ck["optimizer"]["param_groups"][0]["lr"] < 1.2 * cfg.lr * cfg.lr_final_factor

    # the same budget again: already spent, nothing trains and the checkpoint stays
    again = train_nerf(views, cfg, out_dir=tmp_path, progress=False)
    assert again.train_stats["stopped_by"] == "time" and again.train_stats["steps"] == st["steps"]
    assert latest_checkpoint(tmp_path) == ck_path
    for k, v in _params(again).items():
        assert torch.equal(v, _params(model)[k]), k

    # a larger budget continues from the checkpoint, counting the time already spent
    more = train_nerf(views, micro_config(steps=100_000, max_seconds=5.0, lr_final_factor=0.1, checkpoint_every=0),
                      out_dir=tmp_path, progress=False)  # fmt: skip
    st2 = more.train_stats
    assert st2["stopped_by"] == "time" and st2["steps"] > st["steps"] and 5.0 <= st2["seconds"] < 5.5
    assert st2["steps"] - st["steps"] < st["steps"]  # 2 more seconds train fewer steps than the first 3
    assert torch.load(latest_checkpoint(tmp_path), weights_only=True)["step"] == st2["steps"]


def test_time_budget_on_the_real_clock(views):
    model = train_nerf(views, micro_config(steps=10**7, max_seconds=0.5), progress=False)  # returns: it stopped
    assert model.train_stats["stopped_by"] == "time" and model.train_stats["seconds"] >= 0.5
    assert 0 < model.train_stats["steps"] < 10**7
    with pytest.raises(ValueError, match="max_seconds"):
        NerfConfig(max_seconds=0.0)


def test_eval_callback_at_training_times(views, monkeypatch):
    import opformer_mf.nerf.trainer as trainer

    clock = FakeClock(0.1)
    monkeypatch.setattr(trainer, "_clock", clock)
    calls = []

    def on_eval(model, info):
        calls.append(dict(info, training=model.training))
        clock.t += 100.0  # a slow evaluation: must not count as training time

    model = train_nerf(views, micro_config(steps=100_000, max_seconds=2.0), progress=False,
                       eval_at=(0.5, 1.0, 1.02, 5.0), on_eval=on_eval)  # fmt: skip
    assert [t for c in calls for t in c["target_s"]] == [0.5, 1.0, 1.02]  # 5.0 lies past the budget
    assert all(c["seconds"] >= max(c["target_s"]) and c["seconds"] < max(c["target_s"]) + 0.5 for c in calls)
    assert all(not c["training"] for c in calls) and model.training is False
    steps = [c["step"] for c in calls]
    assert steps == sorted(steps) and steps[0] > 0 and calls[-1]["samples"] > calls[0]["samples"] > 0
    assert model.train_stats["stopped_by"] == "time" and model.train_stats["seconds"] < 2.5


def test_distortion_loss_is_off_on_derived_masks_with_an_edge_band(views, caplog, monkeypatch):
    """With known backgrounds (a capture's derived masks) the edge band's colour-over-background targets and the
    distortion loss conflict (BENCHMARKS: 1.1-2.0 dB held-out on the CPU orbit), so the loss drops it there only."""
    from opformer_mf.nerf import trainer

    seen: list[float] = []
    real = trainer._batch_loss

    def spy(renderer, cfg, b, cameras=None):
        seen.append(cfg.distortion_loss_weight)
        return real(renderer, cfg, b, cameras)

    monkeypatch.setattr(trainer, "_batch_loss", spy)
    fields = ("images", "masks", "K", "T_cam_from_obj", "names")
    with_bg = SimpleNamespace(**{k: getattr(views, k) for k in fields},
                              backgrounds=[np.zeros_like(im) for im in views.images])  # fmt: skip
    cfg = micro_config(steps=2, distortion_loss_weight=0.1, edge_band_px=3.0, checkpoint_every=0)
    with caplog.at_level("INFO", logger="opformer_mf.nerf"):
        model = train_nerf(with_bg, cfg, progress=False)
    assert "distortion loss off" in caplog.text and seen and set(seen) == {0.0}
    assert model.config.distortion_loss_weight == 0.1  # the model keeps the config it was asked for
    seen.clear()
    train_nerf(views, cfg, progress=False)  # no backgrounds: the loss as configured
    assert seen and set(seen) == {0.1}


def test_backgrounds_may_carry_alpha_and_must_match_the_images(views):
    from opformer_mf.files import DataError

    fields = ("images", "masks", "K", "T_cam_from_obj", "names")
    rgba = [np.zeros((*im.shape[:2], 4), np.uint8) for im in views.images]
    cfg = micro_config(steps=2, edge_band_px=1.0, checkpoint_every=0)
    model = train_nerf(SimpleNamespace(**{k: getattr(views, k) for k in fields}, backgrounds=rgba), cfg,
                       progress=False)  # fmt: skip
    assert model.train_stats["steps"] == 2
    for bad in ([np.zeros((*im.shape[:2], 2), np.uint8) for im in views.images],
                [np.zeros((8, 8, 3), np.uint8) for _ in views.images], rgba[:-1]):
        with pytest.raises(DataError, match="backgrounds must match the images"):
            train_nerf(SimpleNamespace(**{k: getattr(views, k) for k in fields}, backgrounds=bad), cfg,
                       progress=False)  # fmt: skip


def test_gpu_presets_share_one_recipe_and_differ_in_budget():
    """default and quality are fast's recipe with a larger budget (a longer run of it is never worse), not another
    one (the old default: no distortion loss, 1024 marching steps, lr decayed from the first step)."""
    from opformer_mf.nerf.config import GPU_PRESETS

    budget = {"steps", "min_steps", "target_samples", "max_rays", "preset_name"}
    fast = NerfConfig.preset("fast").to_dict()
    for name in GPU_PRESETS:
        d = NerfConfig.preset(name).to_dict()
        assert {k for k in d if d[k] != fast[k]} <= budget, name
    assert NerfConfig.preset("default").steps > NerfConfig.preset("fast").steps


def test_resolve_preset_picks_the_cpu_preset_and_prices_a_gpu_one(monkeypatch):
    from opformer_mf.nerf import config as nc

    cfg, msg = nc.resolve_preset(None, "cpu")
    assert cfg.preset_name == nc.CPU_PRESET == "cpu" and cfg.device == "cpu"
    assert "no CUDA" in msg and "expected" in msg and f"{cfg.steps} steps" in msg
    assert nc.seconds_per_step(NerfConfig.preset("tiny"), "cpu") > 0
    monkeypatch.setattr(nc, "seconds_per_step", lambda c, dev="cpu", points=4096: 13.0 if c.n_levels == 16 else 0.1)
    cfg, msg = nc.resolve_preset("default", "cpu", steps=100)
    assert cfg.preset_name == "default" and cfg.steps == 100
    assert msg.startswith("GPU preset 'default' on a CPU") and "100 steps x ~13 s a step = ~22 min" in msg
    assert "'cpu': ~2 min" in msg  # 1000 steps x 0.1 s
    _, msg = nc.resolve_preset("tiny", "cpu")
    assert "as asked" in msg and not msg.startswith("GPU preset")


def test_a_budget_never_ends_a_run_before_min_steps(views, monkeypatch):
    import opformer_mf.nerf.trainer as trainer

    monkeypatch.setattr(trainer, "_clock", FakeClock(0.1))
    monkeypatch.setattr(trainer._Run, "warm_up", lambda self: None)  # no estimate: only the loop's rule acts
    model = train_nerf(views, micro_config(steps=1000, max_seconds=0.5, min_steps=20), progress=False)
    st = model.train_stats
    assert st["steps"] == 20 and st["stopped_by"] == "time" and st["seconds"] > 0.5
    assert set(st["stage_seconds"]) >= {"setup", "compile", "train", "checkpoints", "total"}


def test_a_budget_that_cannot_hold_min_steps_fails_before_training(views, tmp_path, monkeypatch, caplog):
    import opformer_mf.nerf.trainer as trainer

    monkeypatch.setattr(trainer._Run, "warm_up", lambda self: 0.5)  # the warm-up measured 0.5 s a step
    out = tmp_path / "run"
    with pytest.raises(trainer.BudgetError, match=r"max_seconds=10 cannot hold the preset's min_steps=100 .*"
                                                  r"give at least 63 s"):  # fmt: skip
        train_nerf(views, micro_config(steps=1000, max_seconds=10.0, min_steps=100), out_dir=out, progress=False)
    assert not out.exists()
    monkeypatch.undo()
    # the real warm-up on the CPU: one timed batch, when a budget has a minimum to check
    with caplog.at_level("INFO", logger="opformer_mf.nerf"):
        model = train_nerf(views, micro_config(steps=6, max_seconds=1e4, min_steps=3), progress=False)
    assert model.train_stats["steps"] == 6 and "NeRF warm-up" in caplog.text


def test_onboarding_reports_its_stages_and_warns_on_a_short_run(views, tmp_path, caplog):
    import json

    from opformer_mf.posed_views import PosedViews
    from opformer_mf.workflows.onboard import onboard_views

    pv = PosedViews(images=views.images, masks=views.masks, K=views.K, T_cam_from_obj=views.T_cam_from_obj,
                    names=list(views.names))  # fmt: skip
    with caplog.at_level("WARNING"):
        res = onboard_views(pv, tmp_path / "onb", micro_config(steps=30), level=0, size=32, progress=False,
                            stage_seconds={"read": 1.5})  # fmt: skip
    st = res.stage_seconds
    assert st["read"] == 1.5 and {"setup", "compile", "train", "checkpoints", "templates", "write"} <= set(st)
    assert all(v >= 0 for v in st.values()) and st["train"] > 0 and st["templates"] > 0
    q = json.loads((tmp_path / "onb" / "quality.json").read_text())
    assert q["stage_seconds"] == pytest.approx(st) and any("only 30 steps" in w for w in q["warnings"])
    assert "only 30 steps" in caplog.text


def test_carve_equals_the_per_cell_projection(views):
    """The visual hull's slab-wise projection keeps exactly the cells a direct per-cell K (R p + t) projection keeps."""
    from opformer_mf.nerf.visual_hull import HullViews, carve

    masks = list(views.masks)
    hv = HullViews.from_masks(masks, views.K, views.T_cam_from_obj, torch.device("cpu"))
    lo, hi, res, dilate, tol = CENTER - 60.0, CENTER + 60.0, 20, 2.0, 0.1
    h = (hi - lo) / res
    ijk = np.stack(np.meshgrid(*[np.arange(res)] * 3, indexing="ij"), -1).reshape(-1, 3)
    p = lo + (ijk + 0.5) * h
    n_seen = np.zeros(len(p), int)
    n_out = np.zeros(len(p), int)
    for i, m in enumerate(masks):
        X = p @ views.T_cam_from_obj[i][:3, :3].T + views.T_cam_from_obj[i][:3, 3]
        uvw = X @ views.K[i].T
        z = X[:, 2]
        u, v = uvw[:, 0] / np.maximum(z, 1e-9), uvw[:, 1] / np.maximum(z, 1e-9)
        H, W = m.shape
        seen = (z > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
        d = hv.dist[i].numpy()[np.clip(np.round(v), 0, H - 1).astype(int), np.clip(np.round(u), 0, W - 1).astype(int)]
        r_px = 0.5 * np.linalg.norm(h) * max(views.K[i][0, 0], views.K[i][1, 1]) / np.maximum(z, 1e-9)
        n_seen += seen
        n_out += seen & (d > r_px + dilate)
    keep_ref = (n_seen > 0) & (n_out <= tol * n_seen)
    got = carve(hv, lo, hi, res, dilate, tol, chunk_points=3 * len(masks) * res * res).numpy().reshape(-1)
    assert 0.05 < keep_ref.mean() < 0.6
    assert (got != keep_ref).sum() <= 2  # float rounding at an exact threshold at most
