"""The training loop shared by the policy and the classifier.

AdamW, linear warm-up then cosine decay, optional EMA weights, a tqdm bar, metrics to
``<out>/metrics.jsonl``, and periodic checkpoints of the *whole* training state in
``<out>/state/`` (weights, EMA, optimizer moments and both RNG states as safetensors, the
rest as JSON; nothing is pickled). Starting a run whose ``<out>/state`` exists resumes it:
the batches, noise draws and updates after the resume are bit-identical to an uninterrupted
run, so a kill loses at most the steps since the last checkpoint.

Run directory::

    config.json       the training config (a resumed run must match it)
    metrics.jsonl     one JSON object per log line: {"step", "split", ...}
    state/            the latest training state (also a loadable model checkpoint)
    model/            the selected model checkpoint (policy: latest EMA; classifier: best)
    summary.json      written when training ends
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from torch import Tensor, nn
from tqdm.auto import tqdm

from ldmg.models.io import save_checkpoint, state_tensors, write_json, write_safetensors
from ldmg.training.data import Windows, to_batch

StepLoss = Callable[[nn.Module, dict[str, Tensor], torch.Generator], tuple[Tensor, dict]]
Evaluate = Callable[[nn.Module], dict[str, float]]


def lr_at(step: int, base_lr: float, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return base_lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class EMA:
    """Exponential moving average of a model's parameters (diffusion_policy's warm-up rule:
    decay = min(max_decay, 1 - (1 + step) ** -power)); buffers are copied."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_decay = max_decay

    def decay(self, step: int) -> float:
        if step <= 0:
            return 0.0
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        d = self.decay(step)
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for e, b in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(b)


@dataclass
class Task:
    """What the loop trains. ``select``: "last" keeps the latest (EMA) weights as the run's
    model; "best" keeps the weights with the highest ``evaluate(...)["score"]``."""

    model: nn.Module
    model_config: Any
    step_loss: StepLoss
    evaluate: Evaluate
    select: str = "last"
    extra: dict | None = None


def _jsonl_append(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row, sort_keys=True) + "\n")


def _truncate_jsonl(path: Path, step: int) -> None:
    """Drop log rows written after ``step`` (by a run killed after its last checkpoint)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
    path.write_text("".join(ln + "\n" for ln in keep))


def _optim_to_files(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], list[dict]]:
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            tensors[f"optim.{idx}.{name}"] = torch.as_tensor(value).detach().clone()
    groups = [
        {k: list(v) if isinstance(v, tuple) else v for k, v in g.items()}
        for g in sd["param_groups"]
    ]
    return tensors, groups


def _optim_from_files(tensors: dict[str, Tensor], groups: list[dict]) -> dict:
    state: dict[int, dict[str, Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = value
    groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()} for g in groups]
    return {"state": state, "param_groups": groups}


class Trainer:
    """Runs a :class:`Task` under a training config (``TrainPolicyConfig`` or
    ``TrainClassifierConfig``) on ``train`` windows."""

    def __init__(self, cfg: Any, task: Task, train: Windows, info: dict | None = None):
        self.cfg = cfg
        self.task = task
        self.train = train
        self.info = info or {}
        self.out = Path(cfg.out)
        self.model = task.model
        self.ema = EMA(self.model, cfg.ema_power, cfg.ema_max_decay) if cfg.use_ema else None
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay
        )
        self.np_rng = np.random.default_rng(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.state: dict[str, Any] = {
            "step": 0,
            "best_score": None,
            "best_step": None,
            "evals_since_best": 0,
            "stopped_early": False,
            "train_seconds": 0.0,
            "wall_seconds": 0.0,
        }

    # -- persistence --------------------------------------------------------------------
    @property
    def sampling_model(self) -> nn.Module:
        return self.ema.model if self.ema is not None else self.model

    def _check_config(self) -> None:
        path = self.out / "config.json"
        mine = self.cfg.to_dict()
        if path.exists():
            theirs = json.loads(path.read_text())
            ignore = {"progress", "num_threads"}
            diff = sorted(k for k in mine if k not in ignore and theirs.get(k) != mine[k])
            if diff:
                raise ValueError(
                    f"{self.out} holds a run with a different config (fields {diff}); "
                    "use another --out or delete it"
                )
        write_json(path, mine)

    def save_state(self) -> None:
        tmp, final, old = self.out / "state.tmp", self.out / "state", self.out / "state.old"
        shutil.rmtree(tmp, ignore_errors=True)
        extra = {"step": self.state["step"], "weights": "ema" if self.ema else "raw"}
        save_checkpoint(tmp, self.sampling_model, self.task.model_config, extra)
        tensors = {f"model.{k}": v for k, v in state_tensors(self.model).items()}
        if self.ema is not None:
            tensors.update({f"ema.{k}": v for k, v in state_tensors(self.ema.model).items()})
        opt_tensors, groups = _optim_to_files(self.opt)
        tensors.update(opt_tensors)
        tensors["rng.torch"] = self.gen.get_state()
        write_safetensors(tmp / "train_state.safetensors", tensors)
        meta = {
            **self.state,
            "np_rng": self.np_rng.bit_generator.state,
            "optim_param_groups": groups,
            "train_config": self.cfg.to_dict(),
        }
        write_json(tmp / "train_state.json", meta)
        if final.exists():
            shutil.rmtree(old, ignore_errors=True)
            final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)

    def try_resume(self) -> bool:
        final, old = self.out / "state", self.out / "state.old"
        src = final if (final / "train_state.json").exists() else old
        if not (src / "train_state.json").exists():
            return False
        state_file = src / "train_state.safetensors"
        try:
            meta = json.loads((src / "train_state.json").read_text())
            tensors = load_file(str(state_file))
        except Exception as e:  # safetensors raises its own error types
            raise ValueError(
                f"cannot resume: {state_file} (or its train_state.json) is damaged "
                f"({' '.join(str(e).split())[:120]}); move {src} away to start over"
            ) from None

        def sub(prefix: str) -> dict[str, Tensor]:
            n = len(prefix)
            return {k[n:]: v for k, v in tensors.items() if k.startswith(prefix)}

        self.model.load_state_dict(sub("model."), strict=True)
        if self.ema is not None:
            self.ema.model.load_state_dict(sub("ema."), strict=True)
        self.opt.load_state_dict(_optim_from_files(tensors, meta["optim_param_groups"]))
        self.gen.set_state(tensors["rng.torch"])
        self.np_rng.bit_generator.state = meta["np_rng"]
        for key in self.state:
            self.state[key] = meta[key]
        return True

    def save_model(self) -> None:
        extra = {**(self.task.extra or {}), "step": self.state["step"], "data": self.info}
        extra["train_config"] = self.cfg.to_dict()
        save_checkpoint(self.out / "model", self.sampling_model, self.task.model_config, extra)

    # -- the loop -----------------------------------------------------------------------
    def log(self, row: dict) -> None:
        _jsonl_append(self.out / "metrics.jsonl", row)

    def evaluate(self) -> bool:
        """Evaluate, log, keep the selected model; returns True to stop early."""
        model = self.sampling_model
        model.eval()
        metrics = self.task.evaluate(model)
        self.model.train()
        step = self.state["step"]
        self.log({"step": step, "split": "val", **metrics})
        if self.task.select == "last":
            return False
        score = metrics["score"]
        if self.state["best_score"] is None or score > self.state["best_score"]:
            self.state.update(best_score=score, best_step=step, evals_since_best=0)
            self.save_model()
            return False
        self.state["evals_since_best"] += 1
        return self.state["evals_since_best"] >= self.cfg.patience

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        self._check_config()
        resumed = self.try_resume()
        _truncate_jsonl(self.out / "metrics.jsonl", self.state["step"])
        if not resumed:
            self.log({"step": 0, "split": "info", **self.info})
        self.model.train()
        bar = tqdm(
            total=cfg.steps,
            initial=self.state["step"],
            disable=not cfg.progress,
            desc=Path(cfg.out).name,
            dynamic_ncols=True,
            mininterval=0.5 if sys.stderr.isatty() else 30.0,
        )
        acc: dict[str, float] = {}
        n_acc, win_seconds = 0, 0.0
        wall_base, t_run = self.state["wall_seconds"], time.perf_counter()
        done = self.state["stopped_early"] or self.state["step"] >= cfg.steps
        while not done:
            t0 = time.perf_counter()
            step = self.state["step"]
            lr = lr_at(step, cfg.lr, cfg.warmup_steps, cfg.steps)
            for g in self.opt.param_groups:
                g["lr"] = lr
            idx = self.np_rng.integers(0, len(self.train), cfg.batch_size)
            batch = to_batch(self.train.gather(idx))
            loss, logs = self.task.step_loss(self.model, batch, self.gen)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            self.state["step"] = step = step + 1
            if self.ema is not None:
                self.ema.update(self.model, step)
            for key, value in {"loss": loss.item(), **logs}.items():
                acc[key] = acc.get(key, 0.0) + float(value)
            n_acc += 1
            dt = time.perf_counter() - t0
            win_seconds += dt
            self.state["train_seconds"] += dt
            bar.update(1)
            stop = False
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {k: v / n_acc for k, v in acc.items()}
                row.update(
                    step=step,
                    split="train",
                    lr=lr,
                    sec_per_step=win_seconds / n_acc,
                    train_seconds=self.state["train_seconds"],
                )
                self.log(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}")
                acc, n_acc, win_seconds = {}, 0, 0.0
            if step % cfg.eval_every == 0 or step == cfg.steps:
                stop = self.evaluate()
                self.state["stopped_early"] = stop
            done = stop or step >= cfg.steps
            if step % cfg.checkpoint_every == 0 or done:
                self.state["wall_seconds"] = wall_base + time.perf_counter() - t_run
                self.save_state()
                if self.task.select == "last":
                    self.save_model()
        bar.close()
        summary = {
            "steps": self.state["step"],
            "stopped_early": self.state["stopped_early"],
            "best_score": self.state["best_score"],
            "best_step": self.state["best_step"],
            "train_seconds": self.state["train_seconds"],
            "wall_seconds": self.state["wall_seconds"],
            "data": self.info,
        }
        write_json(self.out / "summary.json", summary)
        return summary
