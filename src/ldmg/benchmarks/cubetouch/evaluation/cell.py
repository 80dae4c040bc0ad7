"""One CubeTouch cell as a typed spec that runs itself (:class:`CubeCell`).

``ldmg cubes eval`` and ``ldmg cubes reproduce`` (Table I and the ablation) build their cells
as CubeCells and hand them to the harness's resumable runner
(:func:`ldmg.harness.cells.run_cells`), locally or on Ray. A cell's :meth:`CubeCell.identity`
is what decides its outcome: the layout's content hash, the checkpoints' sha256, the
method, runs, seed, settings and :data:`CELL_PROTOCOL`; a cell file on disk with another
identity is stale and is rerun. The checkpoint directories a worker loads are not part of
the identity and are never written to a results file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldmg.benchmarks.cubetouch.evaluation.rollout import (
    CellResult,
    EvalSettings,
    run_cell,
    spec_models,
)
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.layouts import Layout
from ldmg.harness.cells import ARRAYS, content_sha256

__all__ = ["CELL_PROTOCOL", "CubeCell", "cell_result", "pack_arrays"]

# The version of what a cell computes from its identity: bump it when a change to the code
# (the simulator, the sampler, the rollout loop) changes a cell's counts, so that cell files
# written before are rerun instead of reused.
CELL_PROTOCOL = "cubes-cell/1"


@dataclass(frozen=True)
class CubeCell:
    """(layout, method, runs, seed, settings) on a policy and a classifier.

    policy / classifier: the checkpoint directories a worker loads (absolute, or
    ``lerobot:DIR``; None: the shipped ones), with their sha256 in ``checkpoints``
    ((role, sha256) pairs: the identity). trajectories / diagnostics: also keep the
    episodes' traces and the per-denoiser-call diagnostics (written beside the cell file).
    labels: extra (name, value) pairs written into the cell's dict and its identity (the
    ablation's config name and classifier variant). scorer: a description of a scorer
    factory (its ``info``) when the caller passes one to :meth:`run`.
    """

    layout: Layout
    method: str
    runs: int
    seed: int
    settings: EvalSettings = field(default_factory=EvalSettings)
    policy: str | None = None
    classifier: str | None = None
    checkpoints: tuple[tuple[str, str], ...] = ()
    trajectories: bool = False
    diagnostics: bool = False
    labels: tuple[tuple[str, Any], ...] = ()
    scorer: tuple[tuple[str, Any], ...] = ()
    progress: bool = False

    def identity(self) -> dict[str, Any]:
        """What decides this cell's outcome (see the module doc)."""
        return {
            "protocol": CELL_PROTOCOL,
            "layout": self.layout.name,
            "layout_sha256": content_sha256(self.layout.to_dict()),
            "method": self.method,
            "runs": self.runs,
            "seed": self.seed,
            "settings": self.settings.to_dict(),
            "checkpoints": dict(self.checkpoints),
            "scorer_sha256": content_sha256(dict(self.scorer)) if self.scorer else None,
            "arrays": [self.trajectories, self.diagnostics],
            **dict(self.labels),
        }

    def result(self, models: tuple[Any, Any] | None = None, scorer_factory: Any = None) -> Any:
        """The cell's :class:`CellResult` (``models``: the (policy, classifier) to use, else
        the ones the spec names, loaded once per process)."""
        if models is None:
            models = spec_models({"policy": self.policy, "classifier": self.classifier})
        policy, classifier = models
        return run_cell(
            policy,
            classifier,
            self.layout,
            self.method,
            self.runs,
            self.seed,
            self.settings,
            progress=self.progress,
            record_trajectories=self.trajectories,
            collect_diagnostics=self.diagnostics,
            scorer_factory=scorer_factory,
        )

    def run(self, models: tuple[Any, Any] | None = None, scorer_factory: Any = None) -> dict:
        """The cell's dict (``CellResult.to_dict()`` plus the labels), its arrays under
        :data:`ldmg.harness.cells.ARRAYS` when it keeps any."""
        res = self.result(models, scorer_factory)
        d = {**res.to_dict(), **dict(self.labels)}
        arrays = pack_arrays(res, self.trajectories, self.diagnostics)
        if arrays:
            d[ARRAYS] = arrays
        return d


def pack_arrays(res: CellResult, trajectories: bool, diagnostics: bool) -> dict[str, np.ndarray]:
    """A cell's per-episode outcomes, traces and diagnostics as flat arrays (for .npz)."""
    if not (trajectories or diagnostics):
        return {}
    out = {"outcomes": res.outcomes, "steps": res.steps, "out_of_bounds": res.out_of_bounds}
    if trajectories and res.trajectories is not None:
        out["traj_lengths"] = np.array([len(t) for t in res.trajectories], np.int64)
        out["traj"] = np.concatenate(res.trajectories) if res.trajectories else np.zeros((0, 2))
    if diagnostics and res.diagnostics:
        out.update({f"diag/{k}": v for k, v in res.diagnostics.items()})
    return out


def cell_result(d: dict[str, Any], arrays: dict[str, np.ndarray]) -> CellResult:
    """A :class:`CellResult` back from a cell file's dict and its arrays (what the figures
    and diagnostics.npz need)."""
    trajs = None
    if "traj" in arrays:
        ends = np.cumsum(arrays["traj_lengths"])
        trajs = list(np.split(arrays["traj"], ends[:-1])) if len(ends) else []
    diag = {k[5:]: v for k, v in arrays.items() if k.startswith("diag/")} or None
    return CellResult(
        layout=d["layout"],
        method=d["method"],
        runs=d["runs"],
        seed=d["seed"],
        outcomes=arrays["outcomes"],
        steps=arrays["steps"],
        out_of_bounds=arrays["out_of_bounds"],
        wall_s=float(d["wall_s"]),
        outcome_names=CUBE_NAMES,
        target=d.get("target", ""),
        avoid=tuple(d.get("avoid", ())),
        trajectories=trajs,
        diagnostics=diag,
        extra={k: d[k] for k in ("plans", "denoiser_calls_per_plan") if k in d},
    )
