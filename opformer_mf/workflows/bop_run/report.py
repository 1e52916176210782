"""The end of a run (rank 0): the CSV from the merged journals, its BOP scores, the summary with a per-stage time
table, and a PNG grid of pose overlays."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from opformer_mf.bop.evaluate import CORRECT_TH_MSSD
from opformer_mf.bop.results import write_pose_csv
from opformer_mf.files import read_json
from opformer_mf.templates.template_set import TemplateSet

from .config import BopRunConfig
from .journal import image_key, object_key
from .plan import ImageKey, RunPlan

__all__ = ["write_csv", "score_csv", "image_scores", "onboarding_seconds", "time_table", "format_time_table", "overlay_grid"]

log = logging.getLogger(__name__)


def write_csv(plan: RunPlan, records: dict[str, dict]) -> int:
    """Write ``plan.csv_path`` (atomically) from the journal's image records, images in sorted order; returns rows."""
    rows = []
    for key in plan.images:
        rec = records.get(image_key(*key))
        if rec is None or rec.get("status") != "ok":
            continue
        for r in rec["rows"]:
            rows.append({"scene_id": key[0], "im_id": key[1], **r, "time": float(rec["time"])})
    write_pose_csv(plan.csv_path, rows)
    return len(rows)


def score_csv(plan: RunPlan, cfg: BopRunConfig) -> dict[str, Any] | None:
    """BOP19 AR (localization) or BOP24 mAP (detection) of the CSV, as ``opformer-mf bop evaluate`` computes them."""
    if not (plan.has_gt and cfg.score_results):
        return None
    from opformer_mf.bop.evaluate import evaluate

    task = "bop19" if cfg.task == "localization" else "bop24"
    renderer = None
    use_vsd = cfg.use_vsd and task == "bop19"
    if use_vsd:
        from opformer_mf.templates.bop_depth import DatasetDepthRenderer

        renderer = DatasetDepthRenderer(plan.ds.root)
    out = cfg.out / f"scores_{task}.json"
    return evaluate(plan.ds.root, cfg.split, plan.csv_path, task=task, use_vsd=use_vsd, depth_renderer=renderer,
                    out_json=out)  # fmt: skip


def image_scores(plan: RunPlan, cfg: BopRunConfig, records: dict[str, dict]) -> dict[ImageKey, float]:
    """Per-image MSSD recall: mean over the image's GT instances (visible fraction >= 0.1) of the fraction of BOP19's
    MSSD thresholds that the best estimate of the same object meets. For picking the best and worst images."""
    from opformer_mf.bop.errors import mssd_batch, prepare_model

    if not plan.has_gt:
        return {}
    infos = plan.ds.models_info(eval=True)
    models: dict[int, Any] = {}
    out = {}
    for key in plan.images:
        rec = records.get(image_key(*key))
        if rec is None or rec.get("status") != "ok":
            continue
        im = plan.ds.scene(cfg.split, key[0]).image(key[1])
        vals = []
        for g, info in zip(im.gts, im.gt_infos or [None] * len(im.gts)):
            if g.obj_id not in plan.obj_ids or (info is not None and info.visib_fract < 0.1):
                continue
            ests = [r for r in rec["rows"] if r["obj_id"] == g.obj_id]
            if not ests:
                vals.append(0.0)
                continue
            if g.obj_id not in models:
                models[g.obj_id] = prepare_model(g.obj_id, plan.ds.model(g.obj_id, eval=True).vertices, infos[g.obj_id])
            m = models[g.obj_id]
            R = np.array([r["R"] for r in ests]).reshape(-1, 3, 3)
            t = np.array([r["t"] for r in ests]).reshape(-1, 3)
            e = mssd_batch(R, t, np.repeat(g.R[None], len(R), 0), np.repeat(g.t[None], len(R), 0), m).min()
            vals.append(float(np.mean(e / m.diameter < CORRECT_TH_MSSD)))
        if vals:
            out[key] = float(np.mean(vals))
    return out


def _stats(values: list[float]) -> dict[str, float | int]:
    if not values:
        return {"n": 0}
    v = np.asarray(values, np.float64)
    return {"n": int(len(v)), "total_s": float(v.sum()), "median_s": float(np.median(v)),
            "p90_s": float(np.percentile(v, 90)), "max_s": float(v.max())}  # fmt: skip


def onboarding_seconds(plan: RunPlan, cfg: BopRunConfig) -> dict[int, float]:
    """{obj_id: onboarding seconds} of the onboarded objects, from their markers (whichever session made them)."""
    from .onboarding import MARKER, object_dir

    out = {}
    for o in plan.obj_ids:
        marker = object_dir(cfg.out, o) / MARKER
        if marker.is_file():
            out[o] = float(read_json(marker).get("seconds", 0.0))
    return out


def time_table(plan: RunPlan, cfg: BopRunConfig, records: dict[str, dict], extra: dict[str, float]
               ) -> dict[str, dict]:
    """Per-stage times of every session's work (object markers, journals) plus this session's ``extra`` stages."""
    onb = list(onboarding_seconds(plan, cfg).values())
    emb = [records[k]["seconds"] for o in plan.obj_ids if (k := object_key(o, "embed")) in records]
    imgs = [records[k] for key in plan.images if (k := image_key(*key)) in records and records[k].get("status") == "ok"]
    table = {"onboarding per object": _stats(onb), "template embedding per object": _stats(emb),
             "estimation per image": _stats([r["est_s"] for r in imgs]),
             "image time in the CSV (estimation + detection)": _stats([r["time"] for r in imgs])}  # fmt: skip
    parts: dict[str, list[float]] = {}
    for r in imgs:
        for k, v in r.get("timings", {}).items():
            parts.setdefault(k, []).append(float(v))
    for k in sorted(parts):
        if k != "total":
            table[f"  estimator: {k}"] = _stats(parts[k])
    for k, v in extra.items():
        table[k] = {"n": 1, "total_s": float(v), "median_s": float(v), "p90_s": float(v), "max_s": float(v)}
    return table


def format_time_table(table: dict[str, dict]) -> str:
    lines = [f"{'stage':<48} {'n':>5} {'total s':>9} {'median s':>9} {'p90 s':>9}"]
    for name, s in table.items():
        if s.get("n", 0) == 0:
            lines.append(f"{name:<48} {0:>5} {'-':>9} {'-':>9} {'-':>9}")
        else:
            lines.append(f"{name:<48} {s['n']:>5} {s['total_s']:>9.3f} {s['median_s']:>9.3f} {s['p90_s']:>9.3f}")
    return "\n".join(lines)


def _pick_images(plan: RunPlan, records: dict[str, dict], scores: dict[ImageKey, float], n: int) -> list[ImageKey]:
    ok = [k for k in plan.images if records.get(image_key(*k), {}).get("status") == "ok"]
    if scores:
        ranked = sorted((k for k in ok if k in scores), key=lambda k: (-scores[k], k))
        if len(ranked) <= n:
            return ranked
        return ranked[: (n + 1) // 2] + ranked[len(ranked) - n // 2:]
    idx = np.unique(np.linspace(0, len(ok) - 1, min(n, len(ok))).round().astype(int)) if ok else []
    return [ok[i] for i in idx]


def overlay_grid(plan: RunPlan, cfg: BopRunConfig, records: dict[str, dict], sets: dict[int, TemplateSet],
                 scores: dict[ImageKey, float]) -> str | None:
    """``RUN_DIR/overlays.png``: estimated silhouettes (magenta) and, with GT, the true ones (green), for the best and
    worst images by :func:`image_scores` (an even sample without GT). Returns the path, None without images."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from opformer_mf.estimator.overlay import draw_pose_overlay
    from opformer_mf.files import atomic_write_bytes

    keys = _pick_images(plan, records, scores, cfg.overlay_images)
    if not keys:
        return None
    cols = min(4, len(keys))
    rows = (len(keys) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, key in zip(axes.ravel(), keys):
        im = plan.ds.scene(cfg.split, key[0]).image(key[1])
        img = im.load_rgb()
        K = im.camera.K
        if plan.has_gt:
            gts = [(g.obj_id, g.T_cam_from_obj) for g in im.gts if g.obj_id in sets]
            img = draw_pose_overlay(img, K, gts, sets, colour=(0, 255, 0), thickness=1, axes=False)
        img = draw_pose_overlay(img, K, records[image_key(*key)]["rows"], sets, thickness=1)
        ax.imshow(img)
        title = f"scene {key[0]} image {key[1]}: {len(records[image_key(*key)]['rows'])} poses"
        if key in scores:
            title += f", MSSD recall {scores[key]:.2f}"
        ax.set_title(title, fontsize=8)
    fig.suptitle(f"{plan.csv_path.name}: estimates (magenta)" + (" and ground truth (green)" if plan.has_gt else "")
                 + (", best and worst images" if scores else ""), fontsize=10)  # fmt: skip
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    path = cfg.out / "overlays.png"
    atomic_write_bytes(path, buf.getvalue())
    return str(path)
