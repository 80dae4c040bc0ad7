"""The ``scorer_factory`` that puts the latent-dynamics scorer into ``run_cell``.

At each re-planning step ``run_cell`` calls ``factory(layout, full_states)`` with the full
states of the still-running environments (in the order of the policy's batch). The factory
renders and encodes those frames once (z_t = phi(o_t), no grad), and returns a
:class:`ldmg.scorers.LatentDynamicsScorer` with z_t baked in: its ``encoder`` ignores the
sampler's ``cond`` and hands back z_t, so the 40 denoiser calls of one DDIM sample reuse it.
Positives are phi of the layout's target-outcome frames, each obstacle of ``layout.avoid``
its own group (eq. 4); they are computed once per layout (from a given
:class:`ConditionSet` or built on the spot with :func:`build_conditions`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from torch import Tensor

from ldmg.benchmarks.cubetouch.data.store import STATE_KEYS
from ldmg.benchmarks.cubetouch.scorers.latent.conditions import ConditionSet, build_conditions
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.scorers import LatentDynamicsScorer, Metric


class _FixedLatent:
    """The scorer's ``encoder``: returns z_t whatever ``cond`` is (checking the batch)."""

    def __init__(self, z_t: Tensor) -> None:
        self.z_t = z_t

    def __call__(self, cond: Any) -> Tensor:
        if isinstance(cond, dict) and "global_cond" in cond:
            b = cond["global_cond"].shape[0]
            if b != self.z_t.shape[0]:
                raise ValueError(f"z_t has {self.z_t.shape[0]} rows, the policy batch {b}")
        return self.z_t


def stack_states(full_states: Sequence[dict]) -> dict[str, np.ndarray]:
    """A list of ``get_full_state()`` dicts -> one dict of (B, ...) arrays."""
    return {k: np.stack([np.asarray(s[k], np.float64) for s in full_states]) for k in STATE_KEYS}


class LatentScorerFactory:
    """``factory(layout, full_states) -> LatentDynamicsScorer``; see the module docstring.

    encoder: an :class:`~ldmg.benchmarks.cubetouch.scorers.latent.encoder.ObservationEncoder` (phi);
    dynamics: a
    :class:`~ldmg.models.dynamics.LatentDynamics` (h_theta) trained on that encoder's
    latents; conditions: :class:`ConditionSet` s to use for the layouts they match (others
    are built with ``n_conditions`` frames per outcome and ``conditions_seed``); sigma and
    metric: eq. 1's temperature and form ("squared" or DynaGuide's "l2").
    """

    def __init__(
        self,
        encoder: Any,
        dynamics: Any,
        conditions: Iterable[ConditionSet] = (),
        sigma: float = 0.1,
        metric: Metric = "squared",
        n_conditions: int = 20,
        conditions_seed: int = 0,
    ) -> None:
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if metric not in ("squared", "l2"):
            raise ValueError(f"metric must be 'squared' or 'l2', got {metric!r}")
        self.encoder = encoder
        self.dynamics = dynamics
        self.given = list(conditions)
        self.sigma = float(sigma)
        self.metric: Metric = metric
        self.n_conditions = int(n_conditions)
        self.conditions_seed = int(conditions_seed)
        self._sets: dict[str, ConditionSet] = {}
        self._emb: dict[str, dict[str, Tensor]] = {}

    def conditions_for(self, layout: str | Layout) -> ConditionSet:
        """The frames of ``layout``: a given set drawn from its placement, else built."""
        layout = get_layout(layout)
        if layout.name not in self._sets:
            match = [c for c in self.given if c.matches(layout)]
            if match:
                cs = match[0]
            else:
                cs = build_conditions(layout, n=self.n_conditions, seed=self.conditions_seed)
            self._sets[layout.name] = cs
        return self._sets[layout.name]

    def embeddings(self, layout: str | Layout) -> tuple[Tensor, list[Tensor]]:
        """(positives (P, Z), [one (K_j, Z) group per obstacle]) for ``layout``'s goal."""
        layout = get_layout(layout)
        key = layout.name
        if key not in self._emb:
            self._emb[key] = self.conditions_for(layout).embed(self.encoder)
        emb = self._emb[key]
        need = [layout.target, *layout.avoid]
        missing = [c for c in need if c not in emb]
        if missing:
            raise KeyError(f"conditions for layout {key!r} lack the outcomes {missing}")
        return emb[layout.target], [emb[c] for c in layout.avoid]

    def __call__(self, layout: Layout, full_states: list[dict]) -> LatentDynamicsScorer:
        positives, obstacles = self.embeddings(layout)
        z_t = self.encoder.encode_states(stack_states(full_states))
        return LatentDynamicsScorer(
            self.dynamics,
            positives,
            obstacles,
            encoder=_FixedLatent(z_t),
            sigma=self.sigma,
            metric=self.metric,
        )

    @property
    def info(self) -> dict[str, Any]:
        """What results.json should record about this scorer."""
        enc = getattr(self.encoder, "checkpoint", {})
        dyn = getattr(self.dynamics, "checkpoint", {})
        cfg = getattr(self.dynamics, "config", None)
        return {
            "kind": "latent",
            "phi": getattr(getattr(self.encoder, "config", None), "phi", None),
            "variant": getattr(cfg, "variant", None),
            "n_frames": getattr(cfg, "n_frames", None),
            "sigma": self.sigma,
            "metric": self.metric,
            "encoder": {"path": enc.get("path"), "sha256": enc.get("sha256")},
            "dynamics": {"path": dyn.get("path"), "sha256": dyn.get("sha256")},
            "conditions": {
                name: {
                    "n": cs.n,
                    "seed": cs.seed,
                    "stats": cs.stats,
                    "given": any(cs is g for g in self.given),
                }
                for name, cs in self._sets.items()
            },
        }
