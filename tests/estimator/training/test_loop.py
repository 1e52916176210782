"""Training loop: the CPU overfit of a tiny model, resume + validation + the plot, DistributedDataParallel with 2 CPU
processes (gloo) keeping identical weights, time budgets, and the command line."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from opformer_mf.estimator.training.loop import Validator, build_parser, draw_plot, model_preset, train
from opformer_mf.estimator.training.state import load_state

S = 112  # the conftest data folder's crop size: 8 x 8 patches


def test_cpu_overfit_drives_the_loss_down(data_dir, tmp_path, tiny_cfg):
    """Tiny model, the fixture's handful of crops (<= 12), fixed nearest templates, no augmentation: after 60 steps
    the loss of the last 5 steps must be below 0.3 x that of the first 5 and the image->template accuracy > 0.5."""
    torch.manual_seed(0)
    s = train(tiny_cfg(data_dir, tmp_path / "run", steps=60))
    hist = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    first, last = hist[0], hist[-1]
    assert s["steps"] == 60 and last["step"] == 60
    assert last["loss"] < 0.3 * first["loss"], (first["loss"], last["loss"])
    assert last["acc_i2t"] > 0.5 and np.isfinite(last["grad_norm"])
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_resume_validation_and_plot(data_dir, tmp_path, tiny_cfg):
    run = tmp_path / "run"
    cfg = tiny_cfg(data_dir, run, steps=4, ckpt_every=2, val_every=4, val_objects=1, val_images=2, val_level=0,
                    log_every=2)
    s1 = train(cfg)
    assert s1["steps"] == 4 and s1["start_step"] == 0
    st = json.loads((run / "state" / "state.json").read_text())
    assert st["step"] == 4 and len(st["rng"]) == 1
    val = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if "val/match_acc" in x]
    assert [v["step"] for v in val] == [0, 4] and 0 <= val[1]["val/match_acc"] <= 1 and "val/ar" in val[1]
    cfg.steps = 6
    s2 = train(cfg)
    assert s2["start_step"] == 4 and s2["steps"] == 6
    st = json.loads((run / "state" / "state.json").read_text())
    assert st["step"] == 6 and st["scheduler"]["last_epoch"] == 6
    assert all(int(v) == 6 for v in st["param_steps"].values())  # Adam moments continued, not reset
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
    assert steps == [2, 4, 6]
    import cv2

    img = cv2.imread(str(run / "plot.png"))
    assert img is not None and img.shape == (640, 960, 3) and (img < 200).any()
    # Pose scoring: ground truth scores 1, a pose 0.6 diameters off scores 0 on MSSD.
    v = Validator(cfg, S, run / "val", torch.device("cpu"), amp=False)
    gt = {i: v.samples["pose"][i] for i in range(len(v))}
    assert v.score_poses(gt)["ar"] == pytest.approx(1.0)
    off = {}
    for i, T in gt.items():
        T = T.copy()
        T[:3, 3] += [0.6 * v.models[int(v.samples["obj"][i])].diameter, 0, 0]
        off[i] = T
    sc = v.score_poses(off)
    assert sc["ar_mssd"] == 0.0 and sc["ar_mspd"] < 0.5
    assert v.score_poses({i: None for i in gt})["pose_success"] == 0.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_keeps_ranks_identical(data_dir, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc-per-node=2",
           f"--master-port={_free_port()}", "-m", "opformer_mf.estimator.training.loop", "--data", str(data_dir),
           "--out", str(run), "--model-preset", "tiny", "--steps", "3", "--batch", "1", "--templates-per-step", "3",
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



def _fresh(cfg):
    """A new model, optimizer and scheduler of a tiny config (to load a state into)."""
    from opformer_mf.estimator.training.loop import build_model
    from opformer_mf.estimator.training.state import make_optimizer

    model = build_model(cfg, S)
    opt = make_optimizer(model, cfg.lr, cfg.weight_decay, cfg.betas)
    return model, opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)


def test_schedule_warmup_cosine_and_time_budget(data_dir, tmp_path, tiny_cfg):
    from opformer_mf.estimator.training.state import lr_factor

    f = [lr_factor(s, 10, 110, 0.01) for s in range(111)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0) and f[10] == pytest.approx(1.0)
    assert f[60] == pytest.approx(0.01 + 0.99 * 0.5) and f[110] == pytest.approx(0.01)
    assert all(a >= b for a, b in zip(f[10:], f[11:]))  # monotone after the warm-up
    assert lr_factor(20, 10, 1000, 0.0, time_fraction=1.0) == pytest.approx(0.0)  # time budget used up: min lr
    # A time-limited run stops after its first step, saves its state and exports.
    s = train(tiny_cfg(data_dir, tmp_path / "t", steps=50, max_minutes=1e-6, time_schedule=True))
    assert s["stopped_early"] and s["steps"] == 1
    st, _ = load_state(tmp_path / "t" / "state", *_fresh(tiny_cfg(data_dir, tmp_path / "u")))
    assert st["step"] == 1 and st["elapsed_s"] > 0 and (tmp_path / "t" / "model.safetensors").is_file()
