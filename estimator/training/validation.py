"""Validation on a fixed split of UNSEEN objects, every ``--val-every`` steps (rank 0).

Two sets, made once in the run folder and then reused: ``val`` (procedural objects of the training families, seeds
from :data:`VAL_OBJECT_SEED`) and ``heldout`` (objects of the family kept out of training, seeds from
:data:`HELDOUT_OBJECT_SEED`); training objects use seeds 0.. (see ``opformer_mf.synthetic.objects``). Metrics, with
the set's name as prefix: ``match_acc`` = fraction of visible crop patches whose best match over ALL templates of the
object (layer-averaged cosine, foreground template patches) lies within the supervision tolerance of the true
surface point; ``view_acc_30deg`` = top-voted template within 30 deg of the crop's viewpoint; with ``--val-pose`` the
full ``PoseEstimator`` on each crop with its ground-truth visible box, scored with the BOP toolkit's MSSD / MSPD
(``opformer_mf.bop.errors``): ``ar_mssd`` (recall at 0.05..0.5 x diameter), ``ar_mspd`` (recall at 5..50 px x
640 / width, in the scene camera), ``ar`` = their mean (BOP19's AR without VSD: no depth images here).
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from opformer_mf.estimator.model import OPFormer
from opformer_mf.estimator.training.config import TrainConfig
from opformer_mf.geometry import camera_centers
from opformer_mf.synthetic.objects import HELDOUT_OBJECT_SEED, VAL_OBJECT_SEED

__all__ = ["HELDOUT_OBJECT_SEED", "VAL_OBJECT_SEED", "Validator", "make_validators"]

log = logging.getLogger(__name__)


class Validator:
    """Scenes of unseen objects (a data folder) with their templates; see the module doc for the metrics.

    root: the set's folder; made there on first use from ``families`` and ``object_seed`` unless ``premade``.
    prefix: metric-name prefix ("val", "heldout").
    """

    def __init__(self, cfg: TrainConfig, size: int, root: Path, device: torch.device, amp: bool, prefix: str = "val",
                 object_seed: int = VAL_OBJECT_SEED, families: tuple[str, ...] | None = None, n_objects: int = 4,
                 premade: bool = False, workers: int = 1) -> None:  # fmt: skip
        from opformer_mf.estimator.training.data import generate
        from opformer_mf.estimator.training.shards import TemplateStore, read_index, read_shard
        from opformer_mf.synthetic.scenes import DataConfig

        self.cfg, self.size, self.device, self.amp, self.prefix = cfg, size, device, amp, prefix
        root = Path(root)
        if not (root / "index.json").is_file():
            if premade:
                raise FileNotFoundError(f"--val-data {root}: no index.json")
            dcfg = DataConfig(size=size, template_level=cfg.val_level, crops_per_image=1, seed=cfg.seed + 777,
                              shard_images=max(1, cfg.val_images), families=families)  # fmt: skip
            generate(root, n_objects, cfg.val_images, dcfg, workers=workers, progress=False, object_seed=object_seed)
        index = read_index(root)
        if index["config"].size != size:
            raise ValueError(f"{root}: validation data are {index['config'].size} px, the model trains at {size} px")
        self.root = root
        self.scene_width = int(index["config"].scene_width)
        arrays = [read_shard(root / s["file"]) for s in index["shards"] if s["samples"] > 0]
        self.samples = {k: np.concatenate([a[k] for a in arrays]) for k in arrays[0]} if arrays else {}
        self.store = TemplateStore(root)
        self.objects = {o.index: o for o in index["objects"] if not o.failed}
        self.templates = {}  # obj -> TemplateSet (RGB, depth, NOCS: what the PoseEstimator needs)
        self.models = {}  # obj -> opformer_mf.bop PreparedModel
        from opformer_mf.templates.renderer import Renderer

        from opformer_mf.synthetic.objects import load_object_mesh
        from opformer_mf.templates.cad import templates_from_mesh

        with Renderer(size, size) as renderer:
            for i, e in self.objects.items():
                mesh = load_object_mesh(e)
                self.templates[i] = templates_from_mesh(mesh, obj_id=i + 1, level=index["config"].template_level,
                                                        size=size, renderer=renderer, progress=False)  # fmt: skip
                self._add_model(i, mesh)

    def _add_model(self, i: int, mesh) -> None:
        from opformer_mf.bop.errors import prepare_model
        from opformer_mf.bop.writers import compute_model_info

        # Every vertex (exact maxima; prepare_model bounds them with the convex hull, so this stays fast).
        self.models[i] = prepare_model(i + 1, mesh.vertices.astype(np.float64),
                                       compute_model_info(i + 1, mesh.vertices))  # fmt: skip

    def __len__(self) -> int:
        return len(self.samples.get("rgb", ()))

    def _amp(self):
        on = self.amp and self.device.type == "cuda"
        return torch.autocast("cuda", dtype=torch.bfloat16) if on else nullcontext()

    @torch.no_grad()
    def match_accuracy(self, model: OPFormer) -> dict[str, float]:
        from opformer_mf.estimator.matching import similarity
        from opformer_mf.estimator.training.supervision import patch_footprint_mm, patch_points

        dev = self.device
        correct = total = 0
        top_ok = top_n = 0
        for obj, ts in self.templates.items():
            sel = np.nonzero(self.samples["obj"] == obj)[0]
            if not len(sel):
                continue
            rgb = torch.from_numpy(ts.rgb).to(dev).permute(0, 3, 1, 2).float() / 255.0
            nocs = torch.from_numpy(ts.nocs).to(dev)
            mask = torch.from_numpy(ts.mask).to(dev)
            with self._amp():
                emb = model.encode_templates(rgb, nocs.permute(0, 3, 1, 2), mask)
            tp, tv, _ = patch_points(nocs, mask, ts.frame.center, ts.frame.radius)
            tp, tv = tp.reshape(-1, 3), tv.reshape(-1)
            fg = emb.fg.to(dev)
            fp_t = patch_footprint_mm(ts.K[0], ts.poses[0], ts.frame.center)
            n_views = len(ts)
            p_t = tp.shape[0] // n_views
            view_dirs = camera_centers(ts.poses) - ts.frame.center
            for i in sel:
                img = torch.from_numpy(self.samples["rgb"][i]).to(dev).permute(2, 0, 1)[None].float() / 255.0
                with self._amp():
                    desc = model(img, emb)
                sim = similarity(desc.image, desc.templates)[0]  # [P, M_fg]: foreground template patches only
                best = fg.nonzero().squeeze(1)[sim.argmax(1)]  # [P] index into the M template patches
                ip, iv, _ = patch_points(torch.from_numpy(self.samples["nocs"][i].astype(np.float32)).to(dev),
                                         torch.from_numpy(self.samples["mask"][i]).to(dev), ts.frame.center,
                                         ts.frame.radius)  # fmt: skip
                ip, iv = ip[0], iv[0]
                tol = self.cfg.tol_factor * max(fp_t, patch_footprint_mm(self.samples["K"][i], self.samples["pose"][i],
                                                                         ts.frame.center))  # fmt: skip
                d = (ip - tp[best]).norm(dim=1)
                ok = iv & tv[best] & (d < tol)
                correct += int(ok.sum())
                total += int(iv.sum())
                # Template retrieval: is the top-voted view within 30 deg of the crop's viewpoint?
                if iv.any():
                    votes = torch.bincount(best[iv] // p_t, minlength=n_views)
                    top = int(votes.argmax())
                    T = self.samples["pose"][i]
                    v_true = -T[:3, :3].T @ T[:3, 3] - ts.frame.center
                    c = view_dirs[top] @ v_true / (np.linalg.norm(view_dirs[top]) * np.linalg.norm(v_true))
                    top_ok += int(c > math.cos(math.radians(30)))
                    top_n += 1
        return {"match_acc": correct / max(total, 1), "view_acc_30deg": top_ok / max(top_n, 1),
                "patches": float(total)}  # fmt: skip

    @torch.no_grad()
    def estimate_poses(self, model: OPFormer) -> dict[int, np.ndarray | None]:
        """PoseEstimator on every validation crop (its ground-truth visible box as the detection): sample index ->
        T_crop_from_obj [4, 4], or None when it failed."""
        from opformer_mf.estimator.pipeline import Detection, EstimatorConfig, PoseEstimator
        from opformer_mf.bop.results import mask_bbox

        # float32 backbone: the estimator would otherwise cast the model being trained to bf16 in place
        cfg = EstimatorConfig(crop_size=self.size, autocast=self.amp, backbone_dtype="float32")
        est = PoseEstimator(model, config=cfg, device=self.device)
        for ts in self.templates.values():
            est.add_templates(ts)
        out: dict[int, np.ndarray | None] = {}
        for i in range(len(self)):
            obj = int(self.samples["obj"][i])
            mask = self.samples["mask"][i]
            if obj not in self.templates or not mask.any():
                continue
            r = est.estimate(self.samples["rgb"][i], self.samples["K"][i], [Detection(obj + 1, mask_bbox(mask))])[0]
            out[i] = r.T if r.success else None
        return out

    def score_poses(self, poses: dict[int, np.ndarray | None]) -> dict[str, float]:
        """BOP MSSD / MSPD recall of estimated crop-camera poses (None = failure, counted as a miss)."""
        from opformer_mf.bop.errors import mspd_batch, mssd_batch
        from opformer_mf.bop.evaluate import CORRECT_TH_MSPD as mspd_th, CORRECT_TH_MSSD as mssd_th

        hits_mssd, hits_mspd, n_ok = np.zeros(len(mssd_th)), np.zeros(len(mspd_th)), 0
        for i, Te in poses.items():
            if Te is None:
                continue
            n_ok += 1
            obj = int(self.samples["obj"][i])
            Rc = self.samples["R_crop_from_cam"][i]
            Tg = self.samples["pose"][i]
            # Crop camera -> scene camera (same optical centre, rotated): T_scene = [Rc^T | 0] T_crop.
            Rg, tg = Rc.T @ Tg[:3, :3], Rc.T @ Tg[:3, 3]
            Re, te = Rc.T @ Te[:3, :3], Rc.T @ Te[:3, 3]
            pm = self.models[obj]
            e_mssd = mssd_batch(Re[None], te[None], Rg[None], tg[None], pm)[0]
            e_mspd = mspd_batch(Re[None], te[None], Rg[None], tg[None], self.samples["K_scene"][i], pm)[0]
            hits_mssd += e_mssd < mssd_th * pm.diameter
            hits_mspd += e_mspd * 640.0 / self.scene_width < mspd_th
        n = max(len(poses), 1)
        ar_mssd, ar_mspd = float(hits_mssd.mean() / n), float(hits_mspd.mean() / n)
        return {"ar_mssd": ar_mssd, "ar_mspd": ar_mspd, "ar": 0.5 * (ar_mssd + ar_mspd), "pose_success": n_ok / n}

    def pose_recall(self, model: OPFormer) -> dict[str, float]:
        return self.score_poses(self.estimate_poses(model))

    def __call__(self, model: OPFormer) -> dict[str, float]:
        was_training = model.training
        model.eval()
        try:
            t0 = time.perf_counter()
            out = self.match_accuracy(model)
            if self.cfg.val_pose:
                try:
                    out.update(self.pose_recall(model))
                except ImportError as e:  # pipeline / bop not importable: the match metric still stands
                    log.warning("validation: pose estimation skipped (%s)", e)
            out["seconds"] = time.perf_counter() - t0
            return {f"{self.prefix}/{k}": v for k, v in out.items()}
        finally:
            model.train(was_training)


def make_validators(cfg: TrainConfig, size: int, run_dir: Path, device: torch.device, amp: bool,
                    train_families: tuple[str, ...] | None, held_out: str | None) -> list[Validator]:  # fmt: skip
    """The run's validators: ``val`` (``cfg.val_objects`` of the training families, or ``--val-data``) and, when a
    family is held out and ``cfg.val_heldout_objects`` > 0, ``heldout`` (objects of that family only)."""
    root = Path(cfg.val_data) if cfg.val_data else run_dir / "val"
    out = [Validator(cfg, size, root, device, amp, "val", VAL_OBJECT_SEED, train_families, cfg.val_objects,
                     premade=bool(cfg.val_data), workers=cfg.val_workers)]  # fmt: skip
    if held_out and cfg.val_heldout_objects > 0 and not cfg.val_data:
        out.append(Validator(cfg, size, run_dir / "val_heldout", device, amp, "heldout", HELDOUT_OBJECT_SEED,
                             (held_out,), cfg.val_heldout_objects, workers=cfg.val_workers))  # fmt: skip
    return out
