"""Held-out metrics of a classifier by noise level: accuracy, mean confidence, NLL,
expected calibration error and the reliability table."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ldmg.models.classifier import NoisyChunkClassifier


def calibration(probs: Tensor, labels: Tensor, n_bins: int = 10) -> dict:
    """ECE (confidence-weighted |accuracy - confidence| over equal-width confidence bins)
    and the reliability table (per bin: count, mean confidence, accuracy)."""
    conf, pred = probs.max(-1)
    correct = (pred == labels).float()
    edges = torch.linspace(0, 1, n_bins + 1)
    idx = torch.bucketize(conf, edges[1:-1], right=True)
    rows, ece = [], 0.0
    for b in range(n_bins):
        m = idx == b
        n = int(m.sum())
        if n == 0:
            rows.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": 0})
            continue
        c, a = float(conf[m].mean()), float(correct[m].mean())
        ece += n / len(conf) * abs(a - c)
        rows.append(
            {"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": n, "conf": c, "acc": a}
        )
    return {"ece": ece, "reliability": rows}


@torch.no_grad()
def metrics_by_noise(
    model: NoisyChunkClassifier,
    obs: Tensor,
    action: Tensor,
    label: Tensor,
    ks: tuple[int, ...] | list[int],
    seed: int = 1234,
    chunk: int = 8192,
    n_bins: int = 10,
) -> dict[int, dict]:
    """For each k: the chunks noised to level k by the DDPM forward process (k = 0: the
    clean chunk), one fixed noise draw per k from ``seed``. Returns per k: acc, mean_conf,
    nll, ece, reliability."""
    out = {}
    for k in ks:
        gen = torch.Generator().manual_seed(seed + int(k))
        probs = []
        for s in range(0, len(label), chunk):
            a = action[s : s + chunk]
            kk = torch.full((len(a),), int(k), dtype=torch.long)
            if k > 0:
                noise = torch.randn(a.shape, generator=gen)
                a = model.noise_scheduler.add_noise(a, noise, kk)
            probs.append(model(obs[s : s + chunk], a, kk).softmax(-1))
        p = torch.cat(probs)
        conf, pred = p.max(-1)
        nll = -torch.log(p.gather(1, label[:, None]).clamp_min(1e-12)).mean()
        row = {
            "acc": float((pred == label).float().mean()),
            "mean_conf": float(conf.mean()),
            "nll": float(nll),
        }
        row.update(calibration(p, label, n_bins))
        out[int(k)] = row
    return out


def label_shares(label: np.ndarray, n_classes: int = 4) -> list[float]:
    return (np.bincount(np.asarray(label), minlength=n_classes) / max(1, len(label))).tolist()
