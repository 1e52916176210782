"""Resumable training state: weights, AdamW moments, schedule, step, wall time, data position and every rank's RNG.

A state is a folder (``<run>/state/``, replaced atomically as a whole) small enough to carry between GPU jobs:

    state.json                 step, elapsed time, scheduler, optimizer hyper-parameters and per-parameter step
                               counts, RNG of numpy / python per rank, data position, configs, file list + SHA-256
    weights-NN.safetensors     model weights: float32 (``precision="full"``) or float16 matrices + float32 vectors
                               (``"compact"``)
    moments-NN.safetensors     AdamW exp_avg / exp_avg_sq: float32 (full) or bfloat16 (compact: same exponent
                               range as float32, so the tiny second moments do not underflow)
    rng.safetensors            torch (and CUDA) generator states per rank

Tensors are grouped into files of at most ``shard_mib`` MiB (a single larger tensor gets a file of its own). With
``"full"`` a resumed run continues bit for bit; ``"compact"`` halves the state (sizes in BENCHMARKS.md), and a
resumed run follows the uninterrupted one up to the float16 rounding of the weight matrices (below one step's
update for a typical weight). Nothing is unpickled when reading (safetensors + JSON).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from opformer_mf.files import DataError, atomic_dir, atomic_write_bytes

__all__ = ["PRECISIONS", "STATE_FORMAT", "STATE_VERSION", "TrainStateError", "get_rng_state", "load_state",
           "lr_factor", "make_optimizer", "model_state", "save_state", "set_rng_state", "state_files"]

STATE_FORMAT = "opformer-mf.train-state"
STATE_VERSION = 2
PRECISIONS = {"full": (torch.float32, torch.float32), "compact": (torch.float16, torch.bfloat16)}


class TrainStateError(DataError):
    """A training-state folder is missing a file, corrupt, or of another format / architecture."""


# ----------------------------------------------------------------------------------------------------------------
# schedule and optimizer
# ----------------------------------------------------------------------------------------------------------------
def lr_factor(step: int, warmup: int, total: int, min_ratio: float, time_fraction: float = 0.0) -> float:
    """Multiplier of the base lr at ``step`` (0-based count of finished steps): linear warm-up, then cosine.

    time_fraction: elapsed fraction of a time budget; the cosine follows whichever of step and time is further, so a
    run stopped by ``--max-minutes`` still ends at ``min_lr``.
    """
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    t = min(1.0, max((step - warmup) / span, time_fraction))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def make_optimizer(model: nn.Module, lr: float, weight_decay: float, betas: tuple[float, float]
                   ) -> torch.optim.Optimizer:  # fmt: skip
    """AdamW; no weight decay on biases, norms, LayerScale, tokens and position embeddings. On CUDA the fused
    kernel: one launch for all parameters instead of the multi-tensor default's several per group."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim <= 1 or name.endswith(("cls_token", "reg_token", "pos_embed")):
            no_decay.append(p)
        else:
            decay.append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    fused = bool(decay + no_decay) and all(p.is_cuda for p in decay + no_decay)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=fused or None)


def model_state(model: nn.Module) -> tuple[dict[str, Tensor], bool]:
    """(state dict, includes backbone): a frozen pretrained backbone is left out (it comes from its own file)."""
    bb = getattr(model, "backbone", None)
    if bb is not None and bb.frozen and bb.weights_source is not None:
        return model.trainable_state_dict(), False
    return model.state_dict(), True


# ----------------------------------------------------------------------------------------------------------------
# RNG
# ----------------------------------------------------------------------------------------------------------------
def get_rng_state() -> dict[str, Any]:
    """This process's generators: torch (and CUDA) as uint8 tensors, numpy and python as JSON strings."""
    s = np.random.get_state()
    st: dict[str, Any] = {"torch": torch.get_rng_state(),
                          "numpy": json.dumps([s[0], s[1].tolist(), int(s[2]), int(s[3]), float(s[4])]),
                          "python": json.dumps(random.getstate())}  # fmt: skip
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    s = json.loads(st["numpy"])
    np.random.set_state((s[0], np.asarray(s[1], dtype=np.uint32), s[2], s[3], s[4]))
    py = json.loads(st["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    if st.get("cuda") and torch.cuda.is_available() and len(st["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(st["cuda"])


# ----------------------------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------------------------
def _write_sharded(folder: Path, prefix: str, tensors: dict[str, Tensor], limit: int) -> list[str]:
    """Tensors in name order into ``prefix-NN.safetensors`` files of at most ``limit`` bytes each."""
    from safetensors.torch import save

    groups: list[dict[str, Tensor]] = [{}]
    size = 0
    for k in sorted(tensors):
        t = tensors[k].detach().to("cpu").contiguous()
        n = t.numel() * t.element_size()
        if groups[-1] and size + n > limit:
            groups.append({})
            size = 0
        groups[-1][k] = t
        size += n
    names = []
    for i, g in enumerate(groups):
        name = f"{prefix}-{i:02d}.safetensors"
        atomic_write_bytes(folder / name, save(g, metadata={"format": STATE_FORMAT}))
        names.append(name)
    return names


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_state(folder: str | Path, model: nn.Module, opt: torch.optim.Optimizer, sched: Any,
               rng: list[dict[str, Any]], info: dict[str, Any], precision: str = "full",
               shard_mib: float = 15.0) -> Path:  # fmt: skip
    """Write the state folder atomically (see the module doc). info: JSON-able extras (step, elapsed_s, data, ...)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    w_dtype, m_dtype = PRECISIONS[precision]
    limit = int(shard_mib * 2**20)
    msd, with_bb = model_state(model)
    # Vectors (norm gains near 1, biases) stay float32: float16's spacing at 1.0 is 1e-3, about one step's update.
    weights = {k: (v.to(w_dtype) if v.is_floating_point() and v.ndim > 1 else v) for k, v in msd.items()}
    osd = opt.state_dict()
    moments, steps = {}, {}
    for pid, s in osd["state"].items():
        for key in ("exp_avg", "exp_avg_sq"):
            moments[f"{key}.{pid}"] = s[key].to(m_dtype)
        steps[str(pid)] = float(s["step"])
    rng_t = {}
    rng_json = []
    for r, st in enumerate(rng):
        rng_t[f"torch.{r}"] = st["torch"]
        for c, t in enumerate(st.get("cuda", [])):
            rng_t[f"cuda.{r}.{c}"] = t
        rng_json.append({"numpy": st["numpy"], "python": st["python"], "cuda": len(st.get("cuda", []))})
    from safetensors.torch import save

    with atomic_dir(folder, overwrite=True) as tmp:
        files = _write_sharded(tmp, "weights", weights, limit) + _write_sharded(tmp, "moments", moments, limit)
        atomic_write_bytes(tmp / "rng.safetensors", save(rng_t))
        files.append("rng.safetensors")
        doc = {"format": STATE_FORMAT, "version": STATE_VERSION, "precision": precision,
               "includes_backbone": with_bb, "param_groups": osd["param_groups"], "param_steps": steps,
               "scheduler": {k: v for k, v in sched.state_dict().items() if k != "lr_lambdas"},
               "rng": rng_json, "files": {f: _sha256(tmp / f) for f in files}, **info}  # fmt: skip
        atomic_write_bytes(tmp / "state.json", json.dumps(doc, indent=1).encode())
    return Path(folder)


def state_files(folder: str | Path) -> list[Path]:
    """Every file of a state folder (what has to travel to resume elsewhere)."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []


def _read_doc(folder: Path) -> dict[str, Any]:
    path = folder / "state.json"
    if not path.is_file():
        raise TrainStateError(f"{path}: no training state here")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TrainStateError(f"{path}: not valid JSON ({e})") from None
    if doc.get("format") != STATE_FORMAT or doc.get("version") != STATE_VERSION:
        raise TrainStateError(f"{path}: format {doc.get('format')!r} v{doc.get('version')}, this code reads "
                              f"{STATE_FORMAT!r} v{STATE_VERSION}")  # fmt: skip
    for name, digest in doc["files"].items():
        f = folder / name
        if not f.is_file() or _sha256(f) != digest:
            raise TrainStateError(f"{f}: missing or does not match its SHA-256 in state.json")
    return doc


def _load_group(folder: Path, doc: dict[str, Any], prefix: str) -> dict[str, Tensor]:
    from safetensors.torch import load_file

    out: dict[str, Tensor] = {}
    for name in sorted(doc["files"]):
        if name.startswith(prefix + "-"):
            out.update(load_file(str(folder / name)))
    return out


def load_state(folder: str | Path, model: nn.Module, opt: torch.optim.Optimizer, sched: Any
               ) -> tuple[dict[str, Any], list[dict[str, Any]]]:  # fmt: skip
    """Restore model, optimizer and scheduler in place from a state folder -> (state.json dict, RNG per rank)."""
    folder = Path(folder)
    doc = _read_doc(folder)
    weights = _load_group(folder, doc, "weights")
    own = model.state_dict()
    missing = [k for k in own if k not in weights and not (k.startswith("backbone.") and not doc["includes_backbone"])]
    unexpected = [k for k in weights if k not in own]
    bad_shape = [k for k in weights if k in own and own[k].shape != weights[k].shape]
    if missing or unexpected or bad_shape:
        raise TrainStateError(f"{folder}: weights do not match the model (missing {missing[:4]}, unexpected "
                              f"{unexpected[:4]}, other shapes {bad_shape[:4]})")  # fmt: skip
    with torch.no_grad():
        for k, v in weights.items():
            own[k].copy_(v.to(own[k].dtype))
    moments = _load_group(folder, doc, "moments")
    params = [p for g in opt.param_groups for p in g["params"]]
    state = {}
    for pid_s, step in doc["param_steps"].items():
        pid = int(pid_s)
        if pid >= len(params):
            raise TrainStateError(f"{folder}: optimizer state for parameter {pid}, the model has {len(params)}")
        ref = params[pid]
        state[pid] = {"step": torch.tensor(step, dtype=torch.float32),
                      "exp_avg": moments[f"exp_avg.{pid}"].to(ref.dtype).reshape(ref.shape),
                      "exp_avg_sq": moments[f"exp_avg_sq.{pid}"].to(ref.dtype).reshape(ref.shape)}  # fmt: skip
    opt.load_state_dict({"state": state, "param_groups": doc["param_groups"]})
    sched.load_state_dict(dict(doc["scheduler"], lr_lambdas=[None] * len(opt.param_groups)))
    from safetensors.torch import load_file

    rt = load_file(str(folder / "rng.safetensors"))
    rng = []
    for r, js in enumerate(doc["rng"]):
        rng.append({"torch": rt[f"torch.{r}"], "numpy": js["numpy"], "python": js["python"],
                    "cuda": [rt[f"cuda.{r}.{c}"] for c in range(js["cuda"])]})  # fmt: skip
    return doc, rng
