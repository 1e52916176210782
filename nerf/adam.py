"""Adam for NeRF training without ``torch.optim``, whose first optimiser imports ``torch._dynamo`` (seconds of a cold
start).

``torch.optim.Adam``'s numerics (L2 weight decay added to the gradient, not AdamW): ``fused=True`` runs the kernel
``Adam(fused=True)`` runs (``torch._fused_adam_``, CPU and CUDA), ``fused=False`` the formula in plain torch (the
tests' reference). Param groups are dicts as torch's (``params``, ``lr``, ``weight_decay``); with
``_step_supports_amp_scaling`` ``torch.amp.GradScaler`` hands ``step`` its ``grad_scale`` / ``found_inf``, so the
unscaling and the skip of a step with inf/NaN gradients happen on the device, without a sync. The lr schedule is the
caller's: ``set_lr_factor(f)`` sets each group's lr to ``f * initial_lr``. ``state_dict()`` has torch.optim.Adam's
layout (plus ``lr_factor``), so a torch Adam's state loads too.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable

import torch
from torch import Tensor

__all__ = ["Adam"]


class Adam:
    """Adam over ``params`` (tensors, or group dicts with ``params`` and optionally ``lr`` / ``weight_decay``);
    ``fused``: the fused kernel, else the plain-torch formula (see the module docstring)."""

    _step_supports_amp_scaling = True  # GradScaler sets self.grad_scale / self.found_inf around step()

    def __init__(self, params: Iterable, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0, fused: bool = True) -> None:  # fmt: skip
        params = list(params)
        groups = [{"params": params}] if params and isinstance(params[0], Tensor) else params
        self.param_groups: list[dict] = []
        for g in groups:
            g = {"lr": lr, "weight_decay": weight_decay, "betas": tuple(betas), "eps": eps, **g,
                 "params": list(g["params"])}
            g["initial_lr"] = g["lr"]
            self.param_groups.append(g)
        self.fused = fused
        self.lr_factor = 1.0
        self.state: dict[Tensor, dict[str, Tensor]] = {}

    def set_lr_factor(self, factor: float) -> None:
        """Every group's lr becomes ``factor * initial_lr`` (the schedule's value for the next step)."""
        self.lr_factor = float(factor)
        for g in self.param_groups:
            g["lr"] = g["initial_lr"] * self.lr_factor

    def zero_grad(self, set_to_none: bool = True) -> None:
        for g in self.param_groups:
            for p in g["params"]:
                if p.grad is not None:
                    p.grad = None if set_to_none else p.grad.detach().zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on every parameter with a gradient (lazily creating its moments)."""
        scale, found_inf = getattr(self, "grad_scale", None), getattr(self, "found_inf", None)
        for g in self.param_groups:
            buckets: dict[tuple, list[Tensor]] = {}  # the fused op takes one device and dtype per call
            for p in g["params"]:
                if p.grad is not None:
                    if p not in self.state:
                        self.state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                         "exp_avg": torch.zeros_like(p), "exp_avg_sq": torch.zeros_like(p)}
                    buckets.setdefault((p.device, p.dtype), []).append(p)
            for ps in buckets.values():
                st = [self.state[p] for p in ps]
                args = (ps, [p.grad for p in ps], *([s[k] for s in st] for k in ("exp_avg", "exp_avg_sq", "step")))
                (_fused_adam if self.fused else _adam_formula)(*args, g, scale, found_inf)

    def state_dict(self) -> dict:
        """torch.optim.Adam's layout: ``state`` {index: {step, exp_avg, exp_avg_sq}} (the tensors themselves, not
        copies), ``param_groups`` (hyperparameters and parameter indices), plus ``lr_factor``."""
        flat, index = [p for g in self.param_groups for p in g["params"]], itertools.count()
        groups = [{**{k: v for k, v in g.items() if k != "params"}, "params": [next(index) for _ in g["params"]]}
                  for g in self.param_groups]  # fmt: skip
        state = {j: dict(self.state[p]) for j, p in enumerate(flat) if p in self.state}
        return {"state": state, "param_groups": groups, "lr_factor": self.lr_factor}

    def load_state_dict(self, sd: dict) -> None:
        """The moments and steps of ``sd`` (this class's or a torch.optim.Adam's state_dict), copied to the
        parameters' devices and dtypes; the hyperparameters stay this optimiser's. ValueError when the groups, the
        parameter counts or shapes differ."""
        if not isinstance(sd, dict) or not isinstance(sd.get("state"), dict) or "param_groups" not in sd:
            raise ValueError("optimiser state: not an Adam state_dict (no 'state' / 'param_groups')")
        have = [len(g["params"]) for g in self.param_groups]
        saved = [len(g["params"]) for g in sd["param_groups"]]
        if have != saved:
            raise ValueError(f"optimiser state: parameters per group {saved}, this optimiser has {have}")
        index = [j for g in sd["param_groups"] for j in g["params"]]
        by_index = dict(zip(index, (p for g in self.param_groups for p in g["params"])))
        state = {}
        for j, s in sd["state"].items():
            p = by_index.get(j)
            if p is None or any(k not in s for k in ("step", "exp_avg", "exp_avg_sq")) or s["exp_avg"].shape != p.shape:
                got = tuple(s["exp_avg"].shape) if "exp_avg" in s else None
                raise ValueError(f"optimiser state: parameter {j} does not match (state shape {got}, keys "
                                 f"{sorted(s)}; parameter shape {None if p is None else tuple(p.shape)})")
            state[p] = {"step": s["step"].to(p.device, torch.float32, copy=True).reshape(()),
                        "exp_avg": s["exp_avg"].to(p, copy=True), "exp_avg_sq": s["exp_avg_sq"].to(p, copy=True)}
        self.state = state
        if "lr_factor" in sd:
            self.set_lr_factor(sd["lr_factor"])


def _fused_adam(params: list[Tensor], grads: list[Tensor], m: list[Tensor], v: list[Tensor], steps: list[Tensor],
                g: dict, scale: Tensor | None, found_inf: Tensor | None) -> None:
    """torch.optim.adam._fused_adam for one device and dtype: a step skipped where ``found_inf`` is 1 leaves the
    parameters, moments and step counts as they were."""
    dev = params[0].device
    scale = None if scale is None else scale.to(dev, non_blocking=True)
    found_inf = None if found_inf is None else found_inf.to(dev, non_blocking=True)
    torch._foreach_add_(steps, 1)
    torch._fused_adam_(params, grads, m, v, [], steps, lr=g["lr"], beta1=g["betas"][0], beta2=g["betas"][1],
                       weight_decay=g["weight_decay"], eps=g["eps"], amsgrad=False, maximize=False,
                       grad_scale=scale, found_inf=found_inf)  # fmt: skip
    if found_inf is not None:
        torch._foreach_sub_(steps, [found_inf] * len(steps))


def _adam_formula(params: list[Tensor], grads: list[Tensor], m: list[Tensor], v: list[Tensor], steps: list[Tensor],
                  g: dict, scale: Tensor | None, found_inf: Tensor | None) -> None:
    """The pure-torch twin of ``_fused_adam`` (torch.optim.adam._single_tensor_adam); reads found_inf on the host."""
    if found_inf is not None and bool(found_inf):
        return
    (b1, b2), lr, wd, eps = g["betas"], g["lr"], g["weight_decay"], g["eps"]
    for p, grad, m_, v_, t in zip(params, grads, m, v, steps):
        if scale is not None:
            grad.div_(scale.to(grad.device))  # the fused kernel leaves the unscaled gradient too
        t += 1
        grad = grad.add(p, alpha=wd) if wd != 0 else grad
        m_.lerp_(grad, 1.0 - b1)
        v_.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
        n = float(t)
        denom = (v_.sqrt() / math.sqrt(1.0 - b2**n)).add_(eps)
        p.addcdiv_(m_, denom, value=-lr / (1.0 - b1**n))
