"""Resumable training state: a run stopped after N steps and resumed equals an uninterrupted run of 2N steps (full
precision) or follows it closely (compact: float16 weights, bfloat16 moments); files stay under the size limit;
a corrupted file is refused."""

import json

import pytest
import torch

from opformer_mf.estimator.checkpoint import load_model
from opformer_mf.estimator.training.loop import train
from opformer_mf.estimator.training.state import TrainStateError, load_state, save_state, state_files


def _weights(run):
    m, _ = load_model(run / "model.safetensors")
    return {k: v.float() for k, v in m.state_dict().items()}


@pytest.mark.parametrize("precision", ["full", "compact"])
def test_stopped_and_resumed_run_follows_the_uninterrupted_one(data_dir, tmp_path, tiny_cfg, precision):
    kw = dict(steps=6, warmup=2, augment=1.0, ckpt_every=1000, state_precision=precision, export_dtype="float32")
    train(tiny_cfg(data_dir, tmp_path / "a", **kw))
    s1 = train(tiny_cfg(data_dir, tmp_path / "b", job_steps=3, **kw))
    assert s1["steps"] == 3 and s1["stopped_early"]
    # The second job runs elsewhere: only the state folder travels.
    s2 = train(tiny_cfg(data_dir, tmp_path / "c", resume_from=str(tmp_path / "b" / "state"), **kw))
    assert s2["start_step"] == 3 and s2["steps"] == 6 and s2["data_stream"]["start_step"] == 0  # same stream
    wa, wb, wc = _weights(tmp_path / "a"), _weights(tmp_path / "b"), _weights(tmp_path / "c")
    diff = torch.cat([(wa[k] - wc[k]).flatten() for k in wa]).norm()
    moved = torch.cat([(wa[k] - wb[k]).flatten() for k in wa]).norm()  # the last 3 steps' change
    if precision == "full":
        assert diff == 0.0
    else:
        assert diff < 0.1 * moved, (diff, moved)  # float16 rounding of the weight matrices: a small fraction of it
    la = [json.loads(x)["loss"] for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
    assert len(la) >= 1


def test_state_files_are_sharded_small_and_checked(data_dir, tmp_path, tiny_cfg):
    from opformer_mf.estimator.training.loop import build_model
    from opformer_mf.estimator.training.state import get_rng_state, make_optimizer

    cfg = tiny_cfg(data_dir, tmp_path / "r")
    model = build_model(cfg, 112)
    opt = make_optimizer(model, 1e-3, 0.05, (0.9, 0.999))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    loss = sum(p.sum() for p in model.parameters())
    loss.backward()
    opt.step()
    sched.step()
    folder = save_state(tmp_path / "st", model, opt, sched, [get_rng_state()], {"step": 1}, precision="compact",
                        shard_mib=0.25)
    files = state_files(folder)
    shards = [f for f in files if f.name.startswith(("weights-", "moments-"))]
    assert len(shards) >= 3 and all(f.stat().st_size <= 0.25 * 2**20 + 4096 for f in shards)
    doc, rng = load_state(folder, model, opt, sched)
    assert doc["step"] == 1 and len(rng) == 1 and opt.state_dict()["state"][0]["exp_avg"].dtype == torch.float32
    victim = shards[0]
    victim.write_bytes(victim.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(TrainStateError, match="SHA-256"):
        load_state(folder, model, opt, sched)


def test_a_run_continues_from_its_model_file_alone(data_dir, tmp_path, tiny_cfg):
    """--continue-run: a fresh machine holding only the committed model file (float16) carries on the run: its step
    count, training minutes and cosine position, a re-warm-up of --warmup steps, a new data stream."""
    kw = dict(steps=8, warmup=3, lr=1e-3, min_lr=1e-4, log_every=1)
    s1 = train(tiny_cfg(data_dir, tmp_path / "b", job_steps=3, **kw))
    assert s1["steps"] == 3
    s2 = train(tiny_cfg(data_dir, tmp_path / "c", init_weights=str(tmp_path / "b" / "model.safetensors"),
                        continue_run=True, **kw))
    assert s2["start_step"] == 3 and s2["steps"] == 8 and s2["data_stream"]["start_step"] == 3
    assert s2["train_minutes_total"] > s1["train_minutes_total"]
    from opformer_mf.estimator.training.state import lr_factor

    lrs = {r["step"]: r["lr"] for r in map(json.loads, (tmp_path / "c" / "metrics.jsonl").read_text().splitlines())
           if "lr" in r}
    # the lr logged at step k is the next step's: the cosine at k, times the re-warm-up min(1, (k - 3 + 1) / 3)
    for step in (4, 5, 6):
        want = 1e-3 * lr_factor(step, 3, 8, 0.1) * min(1.0, (step - 3 + 1) / 3)
        assert lrs[step] == pytest.approx(want, rel=1e-6), (step, lrs)
    wb, wc = _weights(tmp_path / "b"), _weights(tmp_path / "c")
    assert any(not torch.equal(wb[k], wc[k]) for k in wb)  # it trained
    with pytest.raises(ValueError, match="no training metadata"):
        from opformer_mf.estimator.checkpoint import save_model
        from opformer_mf.estimator.training.loop import build_model

        save_model(tmp_path / "bare.safetensors", build_model(tiny_cfg(data_dir, tmp_path / "x"), 112), {})
        train(tiny_cfg(data_dir, tmp_path / "d", init_weights=str(tmp_path / "bare.safetensors"), continue_run=True,
                       **kw))
