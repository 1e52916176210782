"""Training data: the data folder (generation, resumable), the streaming split over ranks and its exact resume,
online rendering, template selection, and the read-time augmentation."""

import numpy as np
import torch

from opformer_mf.estimator.training.data import (
    DataConfig,
    ItemConfig,
    ShardedTrainingSet,
    TemplateStore,
    generate,
    read_index,
    read_shard,
    select_templates,
)

S = 112  # the conftest data folder's crop size: 8 x 8 patches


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
    from opformer_mf.estimator.training.datasets import OnlineTrainingSet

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
    from opformer_mf.estimator.training.datasets import augment_image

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


def test_resumed_stream_skips_exactly_the_items_already_used(data_dir):
    """A stream told that 3 batches of 2 were used (DataLoader-style, one worker) yields what the full stream yields
    from item 6 on: the same samples with the same augmentation draws."""
    item = ItemConfig(templates_per_step=4, augment=1.0)
    full = ShardedTrainingSet(data_dir, item, seed=5)
    it = iter(full)
    ref = [next(it) for _ in range(9)]
    it2 = iter(ShardedTrainingSet(data_dir, item, seed=5, resume_batches=3, batch_size=2))
    for r in ref[6:]:
        x = next(it2)
        assert int(x["sample_id"]) == int(r["sample_id"]) and torch.equal(x["image"], r["image"])
        assert torch.equal(x["views"], r["views"])


def test_camera_effects_degrade_but_keep_the_outside_black(data_dir):
    from opformer_mf.estimator.training.datasets import camera_effects

    rgb = read_shard(data_dir / read_index(data_dir)["shards"][0]["file"])["rgb"][0].copy()
    rgb[:10] = 0
    changed = 0
    for seed in range(20):
        out = camera_effects(rgb, np.random.default_rng(seed), 1.0)
        assert out.shape == rgb.shape and out.dtype == np.uint8 and (out[:10] == 0).all()
        changed += int(not np.array_equal(out, rgb))
    assert 2 <= changed <= 18  # sometimes, not always


def test_time_budget_keeps_the_jobs_in_flight(tmp_path):
    """Past the deadline no job starts, but the ones already running (one per worker) finish and are kept."""
    import time as _time

    from opformer_mf.estimator.training.data import _run_tasks

    init = ([], DataConfig().to_dict(), str(tmp_path), [0])
    res = _run_tasks(_time.sleep, [0.5] * 6, 2, init, "sleep", False, deadline=_time.perf_counter() + 0.1)
    assert len(res) == 2
