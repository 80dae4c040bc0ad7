"""Protocols: every choice of the CubeTouch pipeline where this project and DynaGuide differ.

A :class:`ProtocolConfig` holds one field per choice, from the expert's waypoint law to the
guidance scale; :data:`PROTOCOLS` has the two presets, ``"ldmg"`` (this project's choices,
the default everywhere) and ``"dynaguide"`` (DynaGuide's released toy code, as read in
``shared/reference/dynaguide-toy.md``). Each stage takes its part through one small method:

=========================  ==========================================================
stage                      reads
=========================  ==========================================================
expert (``BezierExpert``)  :meth:`ProtocolConfig.expert_options`
collection schedule        :attr:`ProtocolConfig.demo_schedule` (``collect_shard``)
env and layout draws       :meth:`ProtocolConfig.env_kwargs` (``CubeTouchEnv``),
                           :meth:`ProtocolConfig.layout_sample_kwargs` (``Layout.sample``)
policy (``PolicyConfig``)  :meth:`ProtocolConfig.policy_overrides`
classifier                 :meth:`ProtocolConfig.classifier_overrides`
guidance / evaluation      :meth:`ProtocolConfig.guidance_overrides`, ``touch_shares``
=========================  ==========================================================

Standard library only, so any stage can import it cheaply.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig

__all__ = ["PROTOCOLS", "ProtocolConfig", "apply_protocol", "get_protocol"]

_CHOICES: dict[str, tuple[Any, ...]] = {
    "waypoint": ("arena", "quadrant"),
    "path_length": ("arc", "polygon"),
    "plan_checks": ("ldmg", "dynaguide", "none"),
    "demo_schedule": ("per_layout", "sequential"),
    "contact": ("substep", "control_step"),
    "layout_redraw": (True, False),
    "layout_shuffle": (True, False),
    "classifier_use_k": (True, False),
    "classifier_loss": ("ce", "softmax_ce"),
    "negatives": ("logsumexp", "mean"),
    "touch_shares": ("all_runs", "touching_only"),
}
# Chunk offsets (steps relative to the latest observation's step t) and the executed slice's
# start; the model configs check them again against their own horizon.
_INT_RANGES: dict[str, tuple[int, int]] = {
    "policy_chunk_start": (-63, 0),
    "policy_action_start": (0, 63),
    "classifier_chunk_start": (-63, 0),
}


@dataclass(frozen=True)
class ProtocolConfig:
    """One value per pipeline choice; the defaults are the ``ldmg`` preset.

    Demonstrations (``ldmg cubes collect``):
      waypoint: the expert's optional Bezier control point, "arena" (uniform over the cube
        centres' range [35.3, 476.7]^2 px) or "quadrant" (DynaGuide's ``rand(2)`` in
        [0, 1]^2 of the [-1, 1] frame, i.e. px in [256, 512)^2).
      path_length: what sets the step count int(50 L): "arc" (the curve's arc length) or
        "polygon" (the control polygon start -> waypoint -> target, DynaGuide).
      plan_checks: "ldmg" (redraw paths that come within 15 px of another cube, reach the
        target before step 9 or exceed 130 points), "dynaguide" (its waypoint clearance
        check, which passes as soon as one cube is > 20/512 away in the [-1, 1] frame), or
        "none".
      demo_schedule: "per_layout" (one kept demo per cube per layout, the layout dropped if
        a cube fails 10 times) or "sequential" (DynaGuide: label i mod 4, a new layout every
        4 kept demos and after 10 failures in a row).
    Env and layouts:
      contact: "substep" (the first contact ends the step in its substep) or "control_step"
        (DynaGuide: ``shapes_collide`` after all 10 substeps).
      layout_redraw: redraw jittered start states that leave the walls or overlap (True)
        or accept them as drawn (False, DynaGuide's evaluation).
      layout_shuffle: honour a layout's ``shuffle`` (True) or never shuffle (False,
        DynaGuide's evaluation script).
    Models:
      policy_chunk_start: the policy's training chunk covers t + s ... t + s + T - 1 for the
        latest observed step t (0 here; -1 in DynaGuide, chunk t-1 ... t+14).
      policy_action_start: first executed entry of the predicted chunk (0 here; 1 in
        DynaGuide, entries [1:15]).
      classifier_chunk_start: the classifier's training chunk starts at t + s (0 in both).
      classifier_use_k: the classifier takes the noise level k as an input.
      classifier_loss: "ce" or "softmax_ce" (DynaGuide's CE on already-softmaxed outputs).
    Guidance and evaluation:
      negatives: how obstacle terms combine, "logsumexp" (paper eq. 1) or "mean"
        (DynaGuide's weights -1/3 on each obstacle's log p).
      scale: the guidance scale s (paper 1.0, DynaGuide's toy 0.5).
      touch_shares: the denominator of the per-cube shares, "all_runs" (the paper's
        Table I, with a None column) or "touching_only" (DynaGuide's analysis).
    """

    waypoint: str = "arena"
    path_length: str = "arc"
    plan_checks: str = "ldmg"
    demo_schedule: str = "per_layout"
    contact: str = "substep"
    layout_redraw: bool = True
    layout_shuffle: bool = True
    policy_chunk_start: int = 0
    policy_action_start: int = 0
    classifier_chunk_start: int = 0
    classifier_use_k: bool = True
    classifier_loss: str = "ce"
    negatives: str = "logsumexp"
    scale: float = 1.0
    touch_shares: str = "all_runs"

    def __post_init__(self) -> None:
        for name, allowed in _CHOICES.items():
            value = getattr(self, name)
            # bool == int in Python: 1 would pass for True without the type test.
            if type(value) is not type(allowed[0]) or value not in allowed:
                raise ValueError(f"protocol field {name}: must be one of {allowed}, got {value!r}")
        for name, (lo, hi) in _INT_RANGES.items():
            value = getattr(self, name)
            if type(value) is not int or not lo <= value <= hi:
                raise ValueError(
                    f"protocol field {name}: must be an integer in [{lo}, {hi}], got {value!r}"
                )
        s = self.scale
        if type(s) not in (int, float) or not (math.isfinite(s) and s >= 0):
            raise ValueError(f"protocol field scale: must be a finite number >= 0, got {s!r}")

    # -- identity and serialisation -----------------------------------------------------
    @property
    def name(self) -> str:
        """The preset this config equals ("ldmg", "dynaguide"), else "custom"."""
        for key, preset in PROTOCOLS.items():
            if preset == self:
                return key
        return "custom"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field plus ``name`` (derived, see :attr:`name`)."""
        return {"name": self.name, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ProtocolConfig:
        """Inverse of :meth:`to_dict` (``name`` is ignored: it is derived from the fields).
        Unknown keys raise ValueError; missing fields take the ``ldmg`` defaults."""
        fields = {f.name for f in dataclasses.fields(cls)}
        data = {k: v for k, v in data.items() if k != "name"}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"protocol: unknown fields {unknown} (allowed: {sorted(fields)})")
        return cls(**data)

    def replace(self, **changes: Any) -> ProtocolConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    # -- what each stage reads ----------------------------------------------------------
    def expert_options(self) -> dict[str, str]:
        """Keyword arguments of :class:`ldmg.benchmarks.cubetouch.data.expert.BezierExpert`."""
        return {
            "waypoint": self.waypoint,
            "path_length": self.path_length,
            "plan_checks": self.plan_checks,
        }

    def layout_sample_kwargs(self) -> dict[str, bool]:
        """Keyword arguments of :meth:`ldmg.benchmarks.cubetouch.sim.layouts.Layout.sample`."""
        return {"redraw": self.layout_redraw, "shuffle": self.layout_shuffle}

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`ldmg.benchmarks.cubetouch.sim.env.CubeTouchEnv` (and ``gym.make``)."""
        return {
            "contact": self.contact,
            "layout_redraw": self.layout_redraw,
            "layout_shuffle": self.layout_shuffle,
        }

    def policy_overrides(self) -> dict[str, int]:
        """Fields of :class:`ldmg.models.policy.PolicyConfig`."""
        return {"chunk_start": self.policy_chunk_start, "action_start": self.policy_action_start}

    def classifier_overrides(self) -> dict[str, Any]:
        """Fields of :class:`ldmg.models.classifier.ClassifierConfig`."""
        return {
            "chunk_start": self.classifier_chunk_start,
            "use_k": self.classifier_use_k,
            "loss": self.classifier_loss,
        }

    def guidance_overrides(self) -> dict[str, Any]:
        """Fields of :class:`ldmg.sampler.GuidanceConfig` (the rule stays per method)."""
        return {"negatives": self.negatives, "scale": float(self.scale)}


PROTOCOLS: dict[str, ProtocolConfig] = {
    "ldmg": ProtocolConfig(),
    "dynaguide": ProtocolConfig(
        waypoint="quadrant",
        path_length="polygon",
        plan_checks="dynaguide",
        demo_schedule="sequential",
        contact="control_step",
        layout_redraw=False,
        layout_shuffle=False,
        policy_chunk_start=-1,
        policy_action_start=1,
        classifier_chunk_start=0,
        classifier_use_k=False,
        classifier_loss="softmax_ce",
        negatives="mean",
        scale=0.5,
        touch_shares="touching_only",
    ),
}


def get_protocol(protocol: str | ProtocolConfig | dict[str, Any]) -> ProtocolConfig:
    """A preset by name, a :class:`ProtocolConfig` as is, or one rebuilt from its dict."""
    if isinstance(protocol, ProtocolConfig):
        return protocol
    if isinstance(protocol, dict):
        return ProtocolConfig.from_dict(protocol)
    if protocol in PROTOCOLS:
        return PROTOCOLS[protocol]
    raise ValueError(
        f"protocol: unknown protocol {protocol!r} (expected one of {sorted(PROTOCOLS)})"
    )


def apply_protocol(
    cfg: TrainPolicyConfig | TrainClassifierConfig, protocol: str
) -> TrainPolicyConfig | TrainClassifierConfig:
    """``cfg`` with ``protocol``'s choices for its model (policy: chunk alignment; classifier:
    chunk alignment, k input and loss) and the protocol's name recorded."""
    proto = get_protocol(protocol)
    if isinstance(cfg, TrainPolicyConfig):
        model = dataclasses.replace(cfg.policy, **proto.policy_overrides())
        return dataclasses.replace(cfg, policy=model, protocol=protocol)
    model = dataclasses.replace(cfg.classifier, **proto.classifier_overrides())
    return dataclasses.replace(cfg, classifier=model, protocol=protocol)
