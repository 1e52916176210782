"""Training pipeline: data folder (generation, resumable, streaming split), the CPU overfit of a tiny model, resume,
validation, the plot, and DistributedDataParallel with 2 CPU processes (gloo) keeping identical weights."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from opformer_mf.estimator.training.loop import TrainConfig, Validator, build_parser, draw_plot, model_preset, train
from opformer_mf.estimator.training.data import (
    DataConfig,
    ShardedTrainingSet,
    ItemConfig,
    TemplateStore,
    generate,
    read_index,
    read_shard,
    select_templates,
)

S = 112  # 8 x 8 patches


@pytest.fixture(autouse=True)
def one_thread():
    # Tiny ops: a second OpenMP thread only adds synchronisation (and is catastrophic on a loaded 2-core box).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train_data") / "tiny"
    cfg = DataConfig(size=S, template_level=0, crops_per_image=2, scene_width=320, scene_height=240, shard_images=3,
                     objects_per_image=(1, 2), seed=1)
    torch.set_num_threads(1)
    generate(root, 2, 6, cfg, workers=1, progress=False)
    return root


def _tiny_cfg(data: Path, out: Path, **kw) -> TrainConfig:
    base = dict(data=str(data), out=str(out), steps=4, batch=2, lr=1e-3, warmup=5, min_lr=1e-4, model_preset="tiny",
                templates_per_step=4, near_templates=4, augment=0.0, device="cpu", workers=0, val_every=0,
                ckpt_every=1000, log_every=5, progress=False)
    base.update(kw)
    return TrainConfig(**base)


# -------------------------------------------------------------------------------------------------------- data
def test_data_folder_is_complete_consistent_and_resumable(data_dir):
    index = read_index(data_dir)
    assert index["n_objects"] == 2 and index["n_images"] == 6 and len(index["shards"]) == 2
    assert index["n_samples"] >= 4
    store = TemplateStore(data_dir)
    for obj in range(2):
        meta = store.meta(obj)
        assert meta["n"] == 12 and meta["frame"].radius > 0  # icosphere level 0
        t = store.load(obj, [0, 5])
        assert t["rgb"].shape == (2, S, S, 3) and t["rgb"].dtype == np.uint8
        assert t["patch_valid"].shape == (2, 64) and t["patch_valid"].any()
        assert (t["patch_fg"] | ~t["patch_valid"]).all()  # valid (>= 30% foreground) implies foreground
    a = read_shard(data_dir / index["shards"][0]["file"])
    assert a["rgb"].dtype == np.uint8 and a["nocs"].dtype == np.float16 and a["mask"].dtype == bool
    for i in range(len(a["rgb"])):
        m = a["mask"][i]
        assert m.sum() > 0.02 * S * S
        assert np.all(a["nocs"][i][~m] == 0) and np.all((a["nocs"][i][m] >= 0) & (a["nocs"][i][m] <= 1))
        # The stored pose and camera reproduce the mask: the projected object centre lies near the masked pixels.
        T, K = a["pose"][i], a["K"][i]
        c = read_index(data_dir)["objects"][int(a["obj"][i])].center
        p = K @ (T[:3, :3] @ np.asarray(c) + T[:3, 3])
        u, v = p[:2] / p[2]
        vv, uu = np.nonzero(m)
        assert uu.min() - 20 <= u <= uu.max() + 20 and vv.min() - 20 <= v <= vv.max() + 20
    again = generate(data_dir, 2, 6, DataConfig(**index["config"].to_dict()), workers=1, progress=False)
    assert again["summary"]["new_images"] == 0 and again["summary"]["new_objects"] == 0
    assert again["n_samples"] == index["n_samples"]


def test_stream_splits_samples_over_ranks_and_items_are_well_formed(data_dir):
    item = ItemConfig(templates_per_step=4, augment=0.0)
    seen = []
    for rank in range(2):
        ds = ShardedTrainingSet(data_dir, item, seed=0, rank=rank, world_size=2, epochs=1)
        seen.append([int(x["sample_id"]) for x in ds])
    n = read_index(data_dir)["n_samples"]
    assert not set(seen[0]) & set(seen[1]) and sorted(seen[0] + seen[1]) == list(range(n))
    x = next(iter(ShardedTrainingSet(data_dir, item, seed=0)))
    assert x["image"].shape == (S, S, 3) and x["tmpl_rgb"].shape == (4, S, S, 3)
    assert x["img_points"].shape == (64, 3) and x["tmpl_points"].shape == (4, 64, 3) and x["tol"] > 0
    assert x["img_valid"].any() and len(set(x["views"].tolist())) == 4


def test_online_stream_renders_items_like_the_shards(data_dir):
    from opformer_mf.estimator.training.data import OnlineTrainingSet

    ds = OnlineTrainingSet(data_dir, ItemConfig(templates_per_step=4), seed=3)
    it = iter(ds)
    x, y = next(it), next(it)
    assert x["image"].shape == (S, S, 3) and x["tmpl_points"].shape == (4, 64, 3)
    assert x["img_valid"].any() and not torch.equal(x["image"], y["image"])
    it.close()


def test_select_templates_nearest_plus_random():
    rng = np.random.default_rng(0)
    dirs = np.eye(3)[[0, 1, 2, 0, 1, 2]] * np.array([1, 1, 1, -1, -1, -1])[:, None]
    sel = select_templates(np.array([1.0, 0.1, 0.0]), dirs, 3, 2, rng)
    assert len(set(sel.tolist())) == 3 and {0, 1} <= set(sel.tolist())


# -------------------------------------------------------------------------------------------------------- training
def test_cpu_overfit_drives_the_loss_down(data_dir, tmp_path):
    """Tiny model, the fixture's handful of crops (<= 12), fixed nearest templates, no augmentation: after 60 steps
    the loss of the last 5 steps must be below 0.3 x that of the first 5 and the image->template accuracy > 0.5."""
    torch.manual_seed(0)
    s = train(_tiny_cfg(data_dir, tmp_path / "run", steps=60))
    hist = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    first, last = hist[0], hist[-1]
    assert s["steps"] == 60 and last["step"] == 60
    assert last["loss"] < 0.3 * first["loss"], (first["loss"], last["loss"])
    assert last["acc_i2t"] > 0.5 and np.isfinite(last["grad_norm"])
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_resume_validation_and_plot(data_dir, tmp_path):
    run = tmp_path / "run"
    cfg = _tiny_cfg(data_dir, run, steps=4, ckpt_every=2, val_every=4, val_objects=1, val_images=2, val_level=0,
                    log_every=2)
    s1 = train(cfg)
    assert s1["steps"] == 4 and s1["start_step"] == 0
    st = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert st["step"] == 4 and len(st["rng"]) == 1
    val = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if "val/match_acc" in x]
    assert [v["step"] for v in val] == [0, 4] and 0 <= val[1]["val/match_acc"] <= 1 and "val/ar" in val[1]
    cfg.steps = 6
    s2 = train(cfg)
    assert s2["start_step"] == 4 and s2["steps"] == 6
    st = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert st["step"] == 6 and st["scheduler"]["last_epoch"] == 6
    assert all(int(v["step"]) == 6 for v in st["optimizer"]["state"].values())  # Adam moments continued, not reset
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
    assert steps == [2, 4, 6]
    import cv2

    img = cv2.imread(str(run / "plot.png"))
    assert img is not None and img.shape == (640, 960, 3) and (img < 200).any()
    # Pose scoring: ground truth scores 1, a pose 0.6 diameters off scores 0 on MSSD.
    v = Validator(cfg, S, run, torch.device("cpu"), amp=False)
    gt = {i: v.samples["pose"][i] for i in range(len(v))}
    assert v.score_poses(gt)["val/ar"] == pytest.approx(1.0)
    off = {}
    for i, T in gt.items():
        T = T.copy()
        T[:3, 3] += [0.6 * v.models[int(v.samples["obj"][i])].diameter, 0, 0]
        off[i] = T
    sc = v.score_poses(off)
    assert sc["val/ar_mssd"] == 0.0 and sc["val/ar_mspd"] < 0.5
    assert v.score_poses({i: None for i in gt})["val/pose_success"] == 0.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_keeps_ranks_identical(data_dir, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
           f"--master-port={_free_port()}", "-m", "opformer_mf.estimator.training.loop", "--data", str(data_dir), "--out",
           str(run), "--model-preset", "tiny", "--steps", "3", "--batch", "1", "--templates-per-step", "3",
           "--workers", "0", "--val-every", "0", "--log-every", "1", "--device", "cpu", "--warmup", "1", "--lr", "1e-3",
           "--no-progress", "--write-rank-hashes"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    h0 = (run / "rank_hash_0.txt").read_text().strip()
    h1 = (run / "rank_hash_1.txt").read_text().strip()
    assert len(h0) == 64 and h0 == h1
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["ranks_in_sync"] and summary["samples"] == 6
    # The weights did change (a no-op step would also keep ranks identical).
    from opformer_mf.estimator.checkpoint import weights_fingerprint
    from opformer_mf.estimator.model import OPFormer

    torch.manual_seed(0)
    m0 = OPFormer(model_preset("tiny", S))
    m0.backbone.unfreeze()
    assert weights_fingerprint(m0) != h0


# -------------------------------------------------------------------------------------------------------- misc
def test_plot_handles_empty_and_nonfinite_histories(tmp_path):
    img = draw_plot(tmp_path / "a.png", [])
    assert img.shape == (640, 960, 3)
    hist = [{"step": i, "loss": float(v)} for i, v in enumerate([10, 5, float("nan"), 0.0, 2])]
    hist.append({"step": 4, "val/match_acc": 0.5})
    img = draw_plot(tmp_path / "b.png", hist)
    assert (tmp_path / "b.png").is_file() and (img != 255).any()


def test_help_documents_the_options():
    text = build_parser().format_help()
    for opt in ("--data", "--out", "--steps", "--batch", "--lr", "--warmup", "--model-preset", "--templates-per-step",
                "--val-every", "--device", "--amp", "--resume", "torchrun"):
        assert opt in text
    with pytest.raises(ValueError, match="preset"):
        model_preset("huge", S)



def test_batched_encoder_decoder_equals_the_per_sample_model_path():
    """The training's one-pass encoder/decoder (per-sample key masks) = OPFormer.encode/decode per sample, and the
    loss through both paths is the same."""
    from opformer_mf.estimator.model import OPFormer
    from opformer_mf.estimator.training.loop import TrainStep, batched_descriptors, sample_descriptors

    torch.manual_seed(0)
    model = OPFormer(model_preset("tiny", S)).eval()
    g = torch.Generator().manual_seed(1)
    b, k, p, d = 3, 2, 64, model.config.dim
    img_tok, tmpl_tok = torch.randn(b, p, d, generator=g), torch.randn(b, k * p, d, generator=g)
    nocs = torch.rand(b, k * p, 3, generator=g)
    fg = torch.rand(b, k * p, generator=g) < torch.tensor([0.3, 0.6, 0.9])[:, None]  # different masks per sample
    with torch.no_grad():
        bi, bt = batched_descriptors(model, img_tok, (8, 8), tmpl_tok, nocs, fg)
        for i in range(b):
            si, st = sample_descriptors(model, img_tok[i : i + 1], (8, 8), tmpl_tok[i : i + 1], nocs[i], fg[i], k)
            assert torch.allclose(bi[i], si, atol=1e-5) and torch.allclose(bt[i][:, fg[i]], st[:, fg[i]], atol=1e-5)
        # Masks matter: sample 0 with sample 2's mask gives other descriptors.
        oi, _ = batched_descriptors(model, img_tok[:1], (8, 8), tmpl_tok[:1], nocs[:1], fg[2:3])
        assert (oi[0] - bi[0]).abs().max() > 1e-3
    # Whole steps: batched and per-sample give the same loss on a real-shaped batch.
    batch = {
        "image": torch.randint(0, 256, (b, S, S, 3), generator=g, dtype=torch.uint8),
        "tmpl_rgb": torch.randint(0, 256, (b, k, S, S, 3), generator=g, dtype=torch.uint8),
        "img_points": torch.rand(b, p, 3, generator=g) * 50, "img_valid": torch.rand(b, p, generator=g) < 0.7,
        "tmpl_nocs": nocs.reshape(b, k, p, 3), "tmpl_fg": fg.reshape(b, k, p),
        "tmpl_points": torch.rand(b, k, p, 3, generator=g) * 50, "tol": torch.full((b,), 6.0),
    }
    batch["tmpl_valid"] = batch["tmpl_fg"]
    cfg = TrainConfig(data="", model_preset="tiny")
    l1, _ = TrainStep(model, cfg, batched=True)(batch)
    l2, parts = TrainStep(model, cfg, batched=False)(batch)
    assert parts["n_i2t"] > 0 and torch.allclose(l1, l2, atol=1e-4, rtol=1e-4)


def test_schedule_warmup_cosine_and_time_budget(data_dir, tmp_path):
    from opformer_mf.estimator.training.loop import lr_factor

    f = [lr_factor(s, 10, 110, 0.01) for s in range(111)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert f[60] == pytest.approx(0.01 + 0.99 * 0.5) and f[110] == pytest.approx(0.01)
    assert all(a >= b for a, b in zip(f[10:], f[11:]))  # monotone after the warm-up
    assert lr_factor(20, 10, 1000, 0.0, time_fraction=1.0) == pytest.approx(0.0)  # time budget used up: min lr
    # A time-limited run stops after its first step, checkpoints and exports.
    s = train(_tiny_cfg(data_dir, tmp_path / "t", steps=50, max_minutes=1e-6, time_schedule=True))
    assert s["stopped_early"] and s["steps"] == 1
    st = torch.load(tmp_path / "t" / "checkpoints" / "last.pt", weights_only=True)
    assert st["step"] == 1 and st["elapsed_s"] > 0 and (tmp_path / "t" / "model.safetensors").is_file()


def test_sync_free_attention_equals_the_model_attention_and_head_padding_is_exact():
    """train._attend (no emptiness check; heads zero-padded to a multiple of 8 for the CUDA fused kernels) = the
    model's MultiHeadAttention, with and without padding, on the small preset's 36-wide heads."""
    from opformer_mf.estimator.model import MultiHeadAttention
    from opformer_mf.estimator.rope import nocs_rope_frequencies, rope_table
    from opformer_mf.estimator.training.loop import _attend

    torch.manual_seed(0)
    attn = MultiHeadAttention(144, 4).eval()
    g = torch.Generator().manual_seed(2)
    x, kv = torch.randn(2, 10, 144, generator=g), torch.randn(2, 30, 144, generator=g)
    rope = rope_table(torch.rand(2, 30, 3, generator=g), nocs_rope_frequencies(36))
    mask = torch.rand(2, 30, generator=g) < 0.5
    mask[:, 0] = True
    with torch.no_grad():
        ref = attn(kv, kv, rope_q=rope, rope_k=rope, key_mask=mask)
        for pad in (False, True):
            out = _attend(attn, kv, kv, rope_q=rope, rope_k=rope, key_mask=mask, pad_heads=pad)
            assert torch.allclose(out, ref, atol=1e-6), pad
        cross = _attend(attn, x, kv, key_mask=mask, pad_heads=True)
        assert torch.allclose(cross, attn(x, kv, key_mask=mask), atol=1e-6)
        # The mask matters (else this would pass with it ignored).
        assert (_attend(attn, x, kv, key_mask=~mask | (torch.arange(30) == 0)) - cross).abs().max() > 1e-3


def test_step_checks_template_masks_and_needs_no_device_sync_for_its_loss():
    """An all-background template set is refused (an all-masked attention row would be NaN); the step's loss and
    every part are device tensors (no .item() in the step)."""
    from opformer_mf.estimator.model import OPFormer
    from opformer_mf.estimator.training.loop import TrainStep, check_template_masks

    fg = torch.ones(3, 2, 64, dtype=torch.bool)
    check_template_masks(fg)
    fg[1] = False
    with pytest.raises(ValueError, match=r"samples \[1\]"):
        check_template_masks(fg)
    torch.manual_seed(0)
    model = OPFormer(model_preset("tiny", S))
    sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "benchmarks"))
    from bench_train import synthetic_batch

    batch = synthetic_batch(2, 2, S, torch.device("cpu"))
    step = TrainStep(model, TrainConfig(data="", model_preset="tiny"))
    loss, parts = step(batch)
    assert loss.dim() == 0 and loss.requires_grad
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 for v in parts.values())
    assert set(parts) == {"loss", "loss_t2i", "loss_i2t", "n_t2i", "n_i2t", "acc_t2i", "acc_i2t"}
    batch["tmpl_fg"][0] = False
    with pytest.raises(ValueError, match="no foreground template patch"):
        step(batch)


def _augment_reference(rgb, rng, strength=1.0):
    """The step-by-step float64 augmentation that train_data.augment_image replaced (same random draws)."""
    import cv2

    S = rgb.shape[0]
    outside = (rgb == 0).all(-1)
    img = rgb
    if rng.random() < 0.3 * strength:
        f = rng.uniform(1.5, 3.5)
        small = max(8, int(S / f))
        img = cv2.resize(cv2.resize(img, (small, small), interpolation=cv2.INTER_AREA), (S, S),
                         interpolation=cv2.INTER_LINEAR)
    if rng.random() < 0.3 * strength:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 1.5))
    x = img.astype(np.float32) / 255.0
    x = x * rng.uniform(1 - 0.2 * strength, 1 + 0.2 * strength, 3)[None, None]
    x = x + rng.uniform(-0.1, 0.1) * strength
    m = x.mean()
    x = (x - m) * rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength) + m
    grey = x.mean(-1, keepdims=True)
    x = grey + (x - grey) * rng.uniform(1 - 0.4 * strength, 1 + 0.3 * strength)
    x = np.clip(x, 0, 1) ** rng.uniform(1 - 0.25 * strength, 1 + 0.25 * strength)
    if rng.random() < 0.3 * strength:
        x = x + rng.normal(0, rng.uniform(0.005, 0.03), x.shape).astype(np.float32)
    out = np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out[outside] = 0
    return out


def test_fast_augmentation_reproduces_the_reference(data_dir):
    from opformer_mf.estimator.training.data import augment_image

    rgb = read_shard(data_dir / read_index(data_dir)["shards"][0]["file"])["rgb"]
    differing = total = 0
    for seed in range(40):
        im = rgb[seed % len(rgb)]
        for strength in (1.0, 0.5):
            a = augment_image(im, np.random.default_rng(seed), strength)
            ref = _augment_reference(im, np.random.default_rng(seed), strength)
            d = np.abs(a.astype(int) - ref.astype(int))
            assert a.dtype == np.uint8 and a.shape == im.shape and d.max() <= 1
            differing += int((d > 0).sum())
            total += d.size
            assert (a[(im == 0).all(-1)] == 0).all()
    assert differing <= 1e-4 * total
    assert not np.array_equal(augment_image(rgb[0], np.random.default_rng(0)), rgb[0])  # it does augment
