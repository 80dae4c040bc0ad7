"""The CALVIN multi-objective evaluation (the paper's Sec. III.B, Table II, Fig. 3).

Every rollout starts from the fixed initial configuration (CALVIN's initial arm joints,
door, drawer, button and switch at 0, both lights off); horizon 80 control steps; the
episode ends at the first completed CALVIN task (:mod:`ldmg.benchmarks.calvin.sim.tasks`). The
methods
differ only in the guidance rule; the base policy, the dynamics model h_theta, the guidance
sets, the scale s, rho and the DDIM schedule (10 steps, M same-k repeats) are shared.

The scorer is :class:`ldmg.scorers.LatentDynamicsScorer` with phi = the scene state
(:func:`ldmg.benchmarks.calvin.data.windows.phi_of_obs`, computed from the policy's own observation,
so
z_t = phi(o_t) costs nothing), DynaGuide's l2 form: d+ = log sum_i exp(-||z_hat - e+_i|| /
alpha) over the 20 door frames (10 door-open, 10 door-close), and one avoid cluster per
negative (J = 2): the 10 switch-on frames and the 10 button-on frames (eq. 4).

Guidance sets (:func:`build_guidance_sets`): the last frames of scripted demonstrations
(:mod:`ldmg.benchmarks.calvin.sim.skills`, noise 0.1, joint jitter 0.03) from the fixed start,
except
that door-open starts with the door drawn in [0, 0.10] and door-close in [0.18, 0.28] (the
only starts from which the skill can move it 0.15); each kept demo completed its skill's
task. A cell's runs advance together in a batch of pybullet clients (one denoiser call on
the batch per DDIM step, :func:`ldmg.harness.runner.run_episodes`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldmg.benchmarks.calvin.data.windows import PHI_DIM, phi_of_obs, policy_obs
from ldmg.benchmarks.calvin.sim.scene import INITIAL_JOINTS
from ldmg.benchmarks.calvin.sim.tasks import NONE, TASKS
from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND
from ldmg.harness.results import CellResult
from ldmg.harness.runner import BatchStep, run_episodes
from ldmg.models.io import load_checkpoint
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.scorers import LatentDynamicsScorer

__all__ = [
    "AVOID",
    "CHECKPOINTS",
    "LAYOUT",
    "SET_NAMES",
    "TARGET",
    "CalvinBatchEnv",
    "build_guidance_sets",
    "build_image_guidance_sets",
    "check_image_models",
    "default_paths",
    "load_guidance_sets",
    "make_scorer",
    "read_guidance_sets",
    "run_cell",
    "run_cell_spec",
]

LAYOUT = "fixed_start"
TARGET = "move_slider_left"  # the door task reachable from the fixed start (door at 0)
AVOID = ("turn_on_lightbulb", "turn_on_led")  # switch-on, button-on: J = 2, in this order
SET_NAMES = ("door_open", "door_close", "switch_on", "button_on")
# The shipped CALVIN models live with the others, in ldmg/assets/checkpoints/calvin.
CHECKPOINTS = Path(__file__).resolve().parents[3] / "assets" / "checkpoints" / "calvin"


def default_paths(phi: str = "state") -> dict[str, Path]:
    """The shipped policy, dynamics model and guidance sets (``phi`` "image": h_theta, the
    sets and the encoder of the image phi)."""
    if phi == "image":
        return {
            "policy": CHECKPOINTS / "policy",
            "dynamics": CHECKPOINTS / "image_dynamics",
            "sets": CHECKPOINTS / "guidance_sets_image.json",
            "encoder": CHECKPOINTS / "image_encoder",
        }
    return {
        "policy": CHECKPOINTS / "policy",
        "dynamics": CHECKPOINTS / "dynamics",
        "sets": CHECKPOINTS / "guidance_sets.json",
    }


# --------------------------------------------------------------------------- environments


class CalvinBatchEnv:
    """N :class:`~ldmg.benchmarks.calvin.sim.env.CalvinTableEnv` (one pybullet DIRECT client each)
    behind
    :class:`ldmg.harness.runner.BatchEnv`; observations are :func:`policy_obs` (21,),
    outcomes index :data:`ldmg.benchmarks.calvin.sim.tasks.TASKS` (-1: none), the trace is the TCP
    position (3,). Every reset starts from the fixed initial configuration."""

    outcome_names = TASKS

    def __init__(self, envs: Sequence[Any], horizon: int = 80) -> None:
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.horizon = int(horizon)
        self._obs: list[dict] = [{} for _ in self.envs]

    def reset(self, seeds: Sequence[int], options: Sequence[dict | None] | None = None):
        if len(seeds) != self.num_envs:
            raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        out = []
        for i, (env, s) in enumerate(zip(self.envs, seeds, strict=True)):
            opt = {
                "robot_joints": np.asarray(INITIAL_JOINTS),
                "scene_obs": np.zeros(6),
                "horizon": self.horizon,
            }
            if options is not None and options[i]:
                opt.update(options[i])
            obs, _ = env.reset(seed=int(s) % (2**32), options=opt)
            self._obs[i] = obs
            out.append(policy_obs(obs["robot_obs"], obs["scene_obs"]))
        return np.stack(out).astype(np.float32)

    def step(self, actions: np.ndarray, rows: np.ndarray) -> BatchStep:
        n = len(rows)
        obs = np.zeros((n, 21), np.float32)
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        outcome, steps = np.full(n, -1, np.int64), np.zeros(n, np.int64)
        for j, (r, a) in enumerate(zip(rows, actions, strict=True)):
            o, _, te, tr, info = self.envs[r].step(np.asarray(a, np.float64))
            self._obs[r] = o
            obs[j] = policy_obs(o["robot_obs"], o["scene_obs"])
            term[j], trunc[j], steps[j] = te, tr, info["t"]
            if te and info["outcome"] not in (None, NONE):
                outcome[j] = TASKS.index(info["outcome"])
        return BatchStep(obs, term, trunc, np.zeros(n, bool), outcome, steps)

    def full_states(self, rows: np.ndarray) -> list[dict]:
        return [dict(self._obs[r]) for r in rows]

    def trace(self, rows: np.ndarray) -> np.ndarray:
        return np.stack([self._obs[r]["robot_obs"][:3] for r in rows]).astype(np.float32)

    def close(self) -> None:  # the envs belong to the pool (reused by the next cell)
        pass


_POOLS: dict[tuple[str, str | None], list[Any]] = {}


def fresh_envs(n: int, source: str = "primitives", data_dir: str | None = None) -> list[Any]:
    """``n`` new envs (each its own pybullet client) for one cell; the caller closes them."""
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv

    return [CalvinTableEnv(source=source, data_dir=data_dir) for _ in range(n)]


def env_pool(n: int, source: str = "primitives", data_dir: str | None = None) -> list[Any]:
    """``n`` envs of this process's pool for a geometry source (created once, reused across
    cells)."""
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv

    pool = _POOLS.setdefault((source, data_dir), [])
    while len(pool) < n:
        pool.append(CalvinTableEnv(source=source, data_dir=data_dir))
    return pool[:n]


# --------------------------------------------------------------------------- guidance sets


def build_guidance_sets(
    n: int = 10, seed: int = 1000, max_tries: int = 200, keep_obs: bool = False
) -> dict[str, Any]:
    """phi of the last frames of ``n`` scripted demos per set (see the module doc):
    {"phi": {name: (n, 10) list}, "outcomes", "starts", "n", "seed"}; with ``keep_obs`` also
    "final_obs" {name: (n, 21) list}, the last frames' policy observations."""
    from ldmg.benchmarks.calvin.sim.env import CalvinTableEnv
    from ldmg.benchmarks.calvin.sim.skills import expected_task, run_skill

    rng = np.random.default_rng(seed)
    env = CalvinTableEnv()
    skills = {
        "door_open": ("slide_left", (0.0, 0.10)),
        "door_close": ("slide_right", (0.18, 0.28)),
        "switch_on": ("switch_on", None),
        "button_on": ("press_button", None),
    }
    phis: dict[str, list] = {}
    starts: dict[str, list] = {}
    finals: dict[str, list] = {}
    for name, (skill, door) in skills.items():
        phis[name], starts[name], finals[name] = [], [], []
        tries = 0
        while len(phis[name]) < n:
            tries += 1
            if tries > max_tries:
                raise RuntimeError(f"guidance set {name}: {n} demos not reached in {max_tries}")
            scene = np.zeros(6)
            if door is not None:
                scene[0] = rng.uniform(*door)
            joints = np.asarray(INITIAL_JOINTS) + 0.03 * rng.standard_normal(7)
            demo = run_skill(env, skill, rng, scene, joints, noise=0.1, max_steps=120)
            if demo.outcome != expected_task(skill, scene):
                continue
            final = policy_obs(demo.final_robot_obs, demo.final_scene_obs)
            phis[name].append(np.round(phi_of_obs(final), 6).tolist())
            starts[name].append(np.round(scene, 6).tolist())
            if keep_obs:
                finals[name].append(np.asarray(final, np.float64).tolist())
    env.close()
    out = {"n": n, "seed": seed, "phi": phis, "starts": starts, "keys": SET_NAMES}
    if keep_obs:
        out["final_obs"] = finals
    return out


def build_image_guidance_sets(
    encoder: Any, n: int = 10, seed: int = 1000, source: str = "primitives"
) -> dict[str, Any]:
    """The guidance sets of the image phi: the same scripted demos as
    :func:`build_guidance_sets` (same ``n`` and ``seed``), their last frames rendered
    (:class:`ldmg.benchmarks.calvin.sim.render.StaticRenderer` at the encoder's image size) and
    encoded;
    ``phi`` holds (n, Z) latents, ``final_obs`` the rendered observations, ``encoder`` the
    encoder's sha256."""
    from ldmg.benchmarks.calvin.models.image_phi import renderer_for

    data = build_guidance_sets(n, seed, keep_obs=True)
    renderer = renderer_for(encoder.config.image_size, source)
    for name in SET_NAMES:
        frames = renderer.render_obs(np.asarray(data["final_obs"][name]))
        with torch.no_grad():
            z = encoder(torch.from_numpy(frames))
        data["phi"][name] = np.round(z.numpy().astype(np.float64), 6).tolist()
    data["phi_kind"] = "image"
    data["encoder"] = {
        "path": encoder.checkpoint.get("path"),
        "sha256": encoder.checkpoint["sha256"],
        "image_size": encoder.config.image_size,
    }
    return data


def read_guidance_sets(path: str | Path) -> dict[str, Any]:
    """The parsed guidance-sets JSON file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no guidance sets at {path} (see `ldmg calvin sets`)")
    try:
        data = json.loads(path.read_text())
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{path}: not a readable guidance-sets JSON file ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("phi"), dict):
        raise ValueError(f"{path}: expected a guidance-sets JSON object with a 'phi' object")
    return data


def load_guidance_sets(path: str | Path, dim: int = PHI_DIM) -> dict[str, torch.Tensor]:
    """{set name: (n, dim) float32 tensor} from a guidance-sets JSON file (``dim``: phi's
    size, 10 for the scene state, the encoder's Z for the image phi)."""
    data = read_guidance_sets(path)
    out = {}
    for name in SET_NAMES:
        if name not in data["phi"]:
            raise ValueError(f"{path}: no guidance set {name!r} (it has {sorted(data['phi'])})")
        try:
            t = torch.tensor(data["phi"][name], dtype=torch.float32)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{path}: set {name!r} is not a list of number lists") from None
        if t.ndim != 2 or t.shape[1] != dim or not len(t):
            raise ValueError(f"{path}: set {name!r} must be (n > 0, {dim}), got {tuple(t.shape)}")
        out[name] = t
    return out


# --------------------------------------------------------------------------- the scorer


class PhiEncoder:
    """The scorer's ``encoder``: z_t = phi of the policy's latest observation."""

    def __call__(self, cond: Any) -> torch.Tensor:
        obs = cond["obs"] if isinstance(cond, dict) else cond
        return phi_of_obs(obs[:, -1])


def make_scorer(
    dynamics: Any,
    sets: dict[str, torch.Tensor],
    alpha: float = 1.0,
    metric: str = "l2",
    encoder: Any = None,
) -> LatentDynamicsScorer:
    """Door frames (open + close) as positives; switch-on and button-on as two obstacles.
    ``encoder``: z_t from the sampler's ``cond`` (None: the scene-state phi,
    :class:`PhiEncoder`; the image phi:
    :class:`ldmg.benchmarks.calvin.models.image_phi.ImagePhi`)."""
    positives = torch.cat([sets["door_open"], sets["door_close"]])
    obstacles = [sets["switch_on"], sets["button_on"]]
    return LatentDynamicsScorer(
        dynamics,
        positives,
        obstacles,
        encoder=encoder if encoder is not None else PhiEncoder(),
        sigma=alpha,
        metric=metric,
    )


# --------------------------------------------------------------------------- cells

_LOADED: dict[str, Any] = {}


def _load_once(path: str | Path, kind: str) -> Any:
    key = f"{kind}:{Path(path).resolve()}"
    if key not in _LOADED:
        _LOADED[key] = load_checkpoint(path, kind)
    return _LOADED[key]


def guidance_config(method: str, scale: float, rho: float, repeats: int) -> GuidanceConfig:
    """``none`` keeps the M same-k repeats at s = 0 (as DynaGuide's control runs), so only
    the guidance differs between methods."""
    rule = "none" if method == "none" else method
    return GuidanceConfig(
        rule=rule,
        scale=0.0 if method == "none" else float(scale),
        repeats=int(repeats),
        repeat_mode="same_k",
        negatives="logsumexp",
        rho=float(rho),
    )


def run_cell(
    policy: Any,
    dynamics: Any,
    sets: dict[str, torch.Tensor],
    method: str,
    runs: int,
    seed: int,
    *,
    scale: float = 1.0,
    rho: float = 0.5,
    alpha: float = 1.0,
    repeats: int = 4,
    horizon: int = 80,
    n_action_steps: int | None = None,
    source: str = "primitives",
    data_dir: str | None = None,
    phi: str = "state",
    encoder: Any = None,
    progress: bool = False,
) -> tuple[CellResult, list[np.ndarray]]:
    """``runs`` rollouts of ``method`` from the fixed start; returns the cell and the TCP
    paths ((L_i, 3) per run). ``source`` / ``data_dir``: the geometry (the project's
    rebuild, or CALVIN's files from ``data_dir``). ``phi``: "state" (the scene state) or
    "image" (``encoder``, a :class:`ldmg.benchmarks.calvin.models.image_phi.CalvinImageEncoder`, on
    frames the
    scorer renders of the current observation at each re-plan)."""
    guidance = guidance_config(method, scale, rho, repeats)
    image_phi = None
    if phi == "image" and guidance.guided:
        from ldmg.benchmarks.calvin.models.image_phi import ImagePhi, renderer_for

        if encoder is None:
            raise ValueError("phi image needs the image encoder")
        image_phi = ImagePhi(encoder, renderer_for(encoder.config.image_size, source, data_dir))
    elif phi not in ("state", "image"):
        raise ValueError(f"phi must be 'state' or 'image', got {phi!r}")
    scorer = make_scorer(dynamics, sets, alpha, encoder=image_phi) if guidance.guided else None
    n_exec = n_action_steps or policy.config.n_action_steps
    # Fresh pybullet clients for every cell: a reused client keeps engine state (contact
    # caches, solver warm starts) that made a cell's rollouts depend on the cells before it.
    envs = fresh_envs(runs, source, data_dir)
    try:
        ep = _run(envs, policy, guidance, runs, seed, horizon, n_exec, scorer, progress, method)
    finally:
        for env in envs:
            env.close()
    return _cell_of(ep, method, seed, image_phi)


def _run(
    envs: list[Any],
    policy: Any,
    guidance: GuidanceConfig,
    runs: int,
    seed: int,
    horizon: int,
    n_exec: int,
    scorer: Any,
    progress: bool,
    method: str,
) -> Any:
    return run_episodes(
        lambda n: CalvinBatchEnv(envs[:n], horizon),
        policy,
        GuidedDDIMSampler(policy.config.schedule, guidance),
        runs,
        seed,
        n_exec=n_exec,
        action_start=policy.config.action_start,
        obs_horizon=policy.config.obs_horizon,
        scorer=scorer,
        record_trajectories=True,
        progress=progress,
        desc=f"calvin/{method}/seed{seed}",
    )


def _cell_of(ep: Any, method: str, seed: int, image_phi: Any) -> tuple[CellResult, list]:
    cell = CellResult.from_episodes(
        ep,
        layout=LAYOUT,
        method=method,
        seed=seed,
        outcome_names=TASKS,
        target=TARGET,
        avoid=AVOID,
        keep=False,
        extra={
            "plans": ep.plans,
            "denoiser_calls_per_plan": ep.denoiser_calls / max(1, ep.plans),
            **(
                {
                    "phi_frames_rendered": image_phi.frames,
                    "phi_render_cpu_s": round(image_phi.render_s, 3),
                }
                if image_phi is not None
                else {}
            ),
        },
    )
    return cell, ep.trajectories or []


def check_image_models(encoder: Any, dynamics: Any, sets: dict[str, Any], where: Any) -> None:
    """Raise ValueError unless the dynamics model and the guidance sets were made with this
    image encoder (their recorded sha256)."""
    sha = encoder.checkpoint["sha256"]
    got = dynamics.checkpoint["extra"].get("encoder", {}).get("sha256")
    if got != sha:
        raise ValueError(
            f"dynamics: {where['dynamics']} was trained on encoder {str(got)[:12]}, "
            f"not {where['encoder']} ({sha[:12]})"
        )
    got = sets.get("encoder", {}).get("sha256")
    if got != sha:
        raise ValueError(
            f"sets: {where['sets']} were encoded by {str(got)[:12]}, not {where['encoder']}"
        )


def run_cell_spec(spec: dict[str, Any]) -> dict[str, Any]:
    """One cell from a JSON-able spec: "method", "runs", "seed", "settings" (scale, rho,
    alpha, repeats, horizon, n_action_steps and, when not the rebuild, source and data_dir),
    "policy", "dynamics", "sets" (paths), "out"
    (the study directory: the TCP paths go to OUT/paths/KEY.npz, one int16 (L, 3) array of
    millimetres per run, and the outcomes) and "key". Returns
    ``CellResult.to_dict()`` plus "spec"."""
    import time

    torch.set_num_threads(int(spec.get("threads", 1)))
    policy = _load_once(spec["policy"], "policy")
    dynamics = _load_once(spec["dynamics"], DYNAMICS_KIND)
    encoder = None
    if spec.get("encoder"):
        from ldmg.benchmarks.calvin.models.image_phi import ENCODER_KIND

        encoder = _load_once(spec["encoder"], ENCODER_KIND)
        check_image_models(encoder, dynamics, read_guidance_sets(spec["sets"]), spec)
    dim = encoder.latent_dim if encoder is not None else PHI_DIM
    sets = load_guidance_sets(spec["sets"], dim)
    t0, c0 = time.perf_counter(), time.process_time()
    cell, paths = run_cell(
        policy,
        dynamics,
        sets,
        spec["method"],
        spec["runs"],
        spec["seed"],
        encoder=encoder,
        **spec["settings"],
    )
    out = Path(spec["out"]) / "paths"
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f"{spec['key']}.tmp.npz"
    np.savez_compressed(
        tmp,
        **{f"run{i:03d}": np.round(1000 * p).astype(np.int16) for i, p in enumerate(paths)},
        outcomes=cell.outcomes,
    )
    tmp.replace(out / f"{spec['key']}.npz")
    d = cell.to_dict()
    d["cpu_s"] = round(time.process_time() - c0, 3)
    d["wall_s"] = round(time.perf_counter() - t0, 3)
    return {**d, "spec": spec}
