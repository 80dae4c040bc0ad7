"""The ``ldmg`` and ``dynaguide`` protocols: ``ldmg`` is byte-identical to the code before
protocols existed, and each DynaGuide choice does what the reference says."""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.data.collect import collect
from ldmg.benchmarks.cubetouch.data.collect_pymunk import collect_shard
from ldmg.benchmarks.cubetouch.data.expert import BezierExpert, dynaguide_clearance_ok
from ldmg.benchmarks.cubetouch.data.protocol import PROTOCOLS, ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.data.store import CubeDataset, CubeWindows
from ldmg.benchmarks.cubetouch.sim.constants import WORLD, px_to_action
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS, _valid_start

LDMG, DG = PROTOCOLS["ldmg"], PROTOCOLS["dynaguide"]


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# -- ldmg: unchanged ---------------------------------------------------------------------
# Digests computed with the code of commit 328d3fe, before protocols existed.
GOLDEN_SHARD = "06ea25924db313b0"  # collect_shard(7, 1, 12)
GOLDEN_ENV = "2930fd49bc270fed"  # _env_rollouts()


# The built-in layouts of that commit (later ones, e.g. the designed geometry layouts, are not
# part of the golden digest).
GOLDEN_LAYOUTS = ("cube_blockade", "diagonal", "early_decision", "late_decision", "random")


def _env_rollouts(**env_kwargs) -> dict[str, np.ndarray]:
    """Three episodes of random actions on each golden layout (draws, physics, contacts)."""
    out = {}
    for name in GOLDEN_LAYOUTS:
        env = CubeTouchEnv("state", name, max_episode_steps=60, **env_kwargs)
        rng = np.random.default_rng(0)
        rows = []
        for ep in range(3):
            o, _ = env.reset(seed=ep)
            rows.append(o)
            for _ in range(60):
                o, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
                rows += [o, np.array([r, info["touched_index"]], np.float32)]
                if term or trunc:
                    break
        out[name] = np.concatenate([np.ravel(x) for x in rows])
    return out


def test_ldmg_collection_is_byte_identical_to_before():
    assert _digest(collect_shard(7, 1, 12)) == GOLDEN_SHARD
    assert _digest(collect_shard(7, 1, 12, protocol="ldmg")) == GOLDEN_SHARD
    assert _digest(collect_shard(7, 1, 12, protocol=ProtocolConfig())) == GOLDEN_SHARD


def test_ldmg_env_is_byte_identical_to_before():
    assert _digest(_env_rollouts()) == GOLDEN_ENV
    assert _digest(_env_rollouts(**LDMG.env_kwargs())) == GOLDEN_ENV


def test_ldmg_preset_is_every_stage_default():
    from ldmg.models.classifier import ClassifierConfig
    from ldmg.models.policy import PolicyConfig
    from ldmg.sampler import GuidanceConfig

    assert ProtocolConfig() == LDMG and LDMG.name == "ldmg"

    def defaults(fn):
        return {k: p.default for k, p in inspect.signature(fn).parameters.items()}

    expert, env = defaults(BezierExpert.__init__), defaults(CubeTouchEnv.__init__)
    assert all(expert[k] == v for k, v in LDMG.expert_options().items())
    assert all(env[k] == v for k, v in LDMG.env_kwargs().items())
    sample = defaults(LAYOUTS["random"].sample)
    assert all(sample[k] == v for k, v in LDMG.layout_sample_kwargs().items())
    policy, clf, guidance = PolicyConfig(), ClassifierConfig(), GuidanceConfig()
    assert all(getattr(policy, k) == v for k, v in LDMG.policy_overrides().items())
    assert all(getattr(clf, k) == v for k, v in LDMG.classifier_overrides().items())
    assert all(getattr(guidance, k) == v for k, v in LDMG.guidance_overrides().items())


# -- the config --------------------------------------------------------------------------
BAD = {
    "waypoint": "uniform",
    "path_length": "chord",
    "plan_checks": True,
    "demo_schedule": "random",
    "contact": "substeps",
    "layout_redraw": 1,
    "layout_shuffle": "no",
    "policy_chunk_start": 1,
    "policy_action_start": -1,
    "classifier_chunk_start": 0.0,
    "classifier_use_k": None,
    "classifier_loss": "mse",
    "negatives": "sum",
    "scale": float("nan"),
    "touch_shares": "cubes",
}


def test_every_field_is_validated_and_named():
    assert set(BAD) == {f.name for f in dataclasses.fields(ProtocolConfig)}
    for name, value in BAD.items():
        with pytest.raises(ValueError, match=rf"protocol field {name}: must be") as err:
            ProtocolConfig(**{name: value})
        assert repr(value) in str(err.value)
    with pytest.raises(ValueError, match=r"one of \('substep', 'control_step'\)"):
        ProtocolConfig(contact="x")
    with pytest.raises(ValueError, match="scale"):
        ProtocolConfig(scale=-0.5)


def test_presets_round_trip_and_names():
    for name, preset in PROTOCOLS.items():
        d = json.loads(json.dumps(preset.to_dict()))
        assert d["name"] == name
        assert ProtocolConfig.from_dict(d) == preset == get_protocol(d) == get_protocol(name)
    custom = DG.replace(contact="substep")
    assert custom.name == "custom" and custom.to_dict()["contact"] == "substep"
    assert ProtocolConfig.from_dict({"contact": "control_step"}).waypoint == "arena"
    with pytest.raises(ValueError, match="unknown fields"):
        ProtocolConfig.from_dict({"contacts": "substep"})
    with pytest.raises(ValueError, match="unknown protocol 'paper'"):
        get_protocol("paper")
    with pytest.raises(ValueError, match="protocol field waypoint"):
        LDMG.replace(waypoint="quadrant ")


# -- the expert --------------------------------------------------------------------------
def test_dynaguide_waypoints_lie_in_the_pixel_quadrant():
    expert = BezierExpert(waypoint_prob=1.0, **DG.expert_options())
    rng = np.random.default_rng(0)
    w = np.array([expert.draw_waypoint(rng) for _ in range(4000)])
    assert np.all(w >= 256) and np.all(w < 512)
    assert w.min() < 260 and w.max() > 508  # fills the quadrant
    # and the arena law covers the whole cube range
    arena = np.array([BezierExpert().draw_waypoint(rng) for _ in range(4000)])
    assert arena.min() < 40 and arena.max() > 470


def test_step_counts_follow_the_control_polygon():
    agent, goal = np.array([450.0, 250.0]), np.array([60.0, 250.0])
    poly = BezierExpert(waypoint_prob=1.0, path_length="polygon")
    arc = BezierExpert(waypoint_prob=1.0, path_length="arc")
    for seed in range(20):
        points, w = poly.draw_path(agent, goal, np.random.default_rng(seed))
        length = (np.linalg.norm(w - agent) + np.linalg.norm(goal - w)) / (WORLD / 2)
        assert len(points) == int(50 * length)
        np.testing.assert_allclose(points[-1], goal)
        # same draw, arc length: never more steps (the curve is inside its polygon)
        points_arc, w_arc = arc.draw_path(agent, goal, np.random.default_rng(seed))
        np.testing.assert_array_equal(w, w_arc)
        assert len(points_arc) <= len(points)
        # equal spacing along the curve in both
        for p in (points, points_arc):
            steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
            assert steps.std() < 0.05 * steps.mean()
    straight = BezierExpert(waypoint_prob=0.0, path_length="polygon")
    points, w = straight.draw_path(agent, goal, np.random.default_rng(0))
    assert w is None and len(points) == int(50 * 390 / 256)


def test_dynaguide_clearance_check_quirk():
    w = np.array([200.0, 200.0])
    cubes = np.array([[205.0, 200.0], [200.0, 204.0], [197.0, 197.0], [400.0, 400.0]])
    assert dynaguide_clearance_ok(w, cubes)  # three cubes within 10 px: still passes
    assert not dynaguide_clearance_ok(w, cubes[:3])  # fails only when every cube is close
    assert not dynaguide_clearance_ok(w, np.array([[209.0, 200.0]]))  # 9 px < 20/512 * 256
    assert dynaguide_clearance_ok(w, np.array([[211.0, 200.0]]))


def test_dynaguide_plans_are_never_redrawn_on_real_layouts():
    expert = BezierExpert(**DG.expert_options())
    rng = np.random.default_rng(1)
    for _ in range(50):
        agent, cubes, angles = LAYOUTS["random"].sample(rng)
        state = {"agent_pos": agent, "cube_pos": cubes, "cube_angle": angles}
        plan = expert.plan(state, int(rng.integers(4)), rng)
        assert plan.tries == 1 and plan.checked


# -- contact timing ----------------------------------------------------------------------
GRAZE = {  # the agent sweeps past Blue's corner within one step and is clear at its end
    "agent_pos": np.array([100.0, 100.0]),
    "agent_vel": np.array([600.0, 0.0]),
    "cube_pos": np.array([[130.0, 146.3], [400.0, 400.0], [60.0, 450.0], [450.0, 60.0]]),
    "cube_angle": np.array([np.pi / 4, 0.0, 0.0, 0.0]),
}
AHEAD = px_to_action(np.array([160.0, 100.0]))


def test_control_step_contact_misses_a_mid_step_graze():
    env = CubeTouchEnv(contact="substep")
    env.set_full_state(GRAZE)
    _, reward, term, _, info = env.step(AHEAD)
    assert term and reward == 1.0 and info["touched"] == "blue"

    env = CubeTouchEnv(contact="control_step")
    env.set_full_state(GRAZE)
    _, reward, term, _, info = env.step(AHEAD)
    assert not term and reward == 0.0 and info["touched"] is None
    s = env.get_full_state()
    assert s["agent_pos"][0] > 150  # it kept moving through all ten substeps
    assert np.linalg.norm(s["cube_pos"][0] - GRAZE["cube_pos"][0]) > 0.5  # Blue was pushed


def test_control_step_credits_the_cube_in_contact_at_the_step_end():
    state = {**GRAZE, "cube_pos": GRAZE["cube_pos"].copy()}
    state["cube_pos"][1] = [205.0, 100.0]  # Red straight ahead, past Blue's corner
    into_red = px_to_action(np.array([205.0, 100.0]))
    result = {}
    for contact in ("substep", "control_step"):
        env = CubeTouchEnv(contact=contact)
        env.set_full_state(state)
        for _ in range(20):
            _, _, term, _, info = env.step(into_red)
            if term:
                break
        result[contact] = (info["touched"], info["steps"])
    # the graze of Blue's corner ends the episode only when contact is checked every substep
    assert result == {"substep": ("blue", 1), "control_step": ("red", 2)}


def test_control_step_credits_the_deepest_overlap():
    env = CubeTouchEnv(contact="control_step")
    state = {**GRAZE, "agent_pos": np.array([200.0, 200.0]), "agent_vel": np.zeros(2)}
    state["cube_pos"] = np.array([[200.0, 163.0], [230.0, 200.0], [60.0, 450.0], [450.0, 60.0]])
    state["cube_angle"] = np.zeros(4)
    env.set_full_state(state)  # Blue overlaps the disc by 3 px, Red by 10 px
    assert env._touching() == 1
    state["cube_pos"][1] = [260.0, 200.0]
    env.set_full_state(state)
    assert env._touching() == 0
    state["cube_pos"][0] = [200.0, 150.0]
    env.set_full_state(state)
    assert env._touching() == -1


def test_control_step_fast_path_is_exact():
    def run(fast: bool, seed: int):
        env = CubeTouchEnv(max_episode_steps=120, contact="control_step")
        env.fast_free_flight = fast
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        goal = rng.uniform(-0.9, 0.9, 2)
        traj = []
        for _ in range(120):
            _, _, term, trunc, info = env.step(goal + rng.uniform(-0.05, 0.05, 2))
            s = env.get_full_state()
            traj.append(np.concatenate([s["agent_pos"], s["agent_vel"], s["cube_pos"].ravel()]))
            if term or trunc:
                break
        return np.array(traj), info["touched"]

    touched = 0
    for seed in range(6):
        (a, ta), (b, tb) = run(True, seed), run(False, seed)
        np.testing.assert_array_equal(a, b)
        assert ta == tb
        touched += ta is not None
    assert touched >= 2


def test_contact_is_validated():
    with pytest.raises(ValueError, match="contact: expected one of"):
        CubeTouchEnv(contact="end")
    with pytest.raises(ValueError, match="layout_redraw"):
        CubeTouchEnv(layout_redraw="no")


# -- layout draws ------------------------------------------------------------------------
def test_as_drawn_layouts_take_the_first_draw():
    lay = LAYOUTS["cube_blockade"]
    invalid = 0
    for seed in range(40):
        first = lay.sample(np.random.default_rng(seed), redraw=False)
        again = lay.sample(np.random.default_rng(seed))
        if _valid_start(first[0], first[1]):
            for x, y in zip(first, again, strict=True):
                np.testing.assert_array_equal(x, y)
        else:
            invalid += 1
            assert not np.array_equal(first[1], again[1])
    assert invalid > 10  # most of DynaGuide's blockade draws fail the margin checks
    # the env draws the same way on reset (gymnasium seeds np_random like default_rng)
    env = CubeTouchEnv(layout="cube_blockade", **DG.env_kwargs())
    for seed in range(10):
        env.reset(seed=seed)
        _, cubes, _ = lay.sample(np.random.default_rng(seed), redraw=False)
        np.testing.assert_array_equal(env.get_full_state()["cube_pos"], cubes)


def test_unshuffled_layouts_keep_the_cube_order():
    lay = LAYOUTS["early_decision"]
    slots = np.array([c.xy for c in lay.cubes])
    rng = np.random.default_rng(0)
    for _ in range(30):
        _, cubes, _ = lay.sample(rng, shuffle=False)
        assert np.all(np.abs(cubes - slots) <= 90)
    moved = [np.any(np.abs(lay.sample(rng)[1] - slots) > 90) for _ in range(30)]
    assert any(moved)


# -- collection --------------------------------------------------------------------------
def test_dynaguide_collection_schedule(tmp_path):
    out = collect_shard(2, 0, 16, protocol="dynaguide")
    np.testing.assert_array_equal(out["label"], np.arange(16) % 4)
    ids = out["layout"]
    assert ids[0] == 0 and np.all(np.diff(ids) >= 0) and np.all(np.diff(ids) <= 1)
    assert np.all(np.bincount(ids) <= 4)
    assert np.all(ids[4:] > ids[3]) and np.all(ids[8:] > ids[7])  # redrawn every 4 kept
    assert out["length"].min() >= 8
    assert int(out["layouts_drawn"]) == 4 + int(out["layouts_dropped"])

    store = tmp_path / "dg.zarr"
    collect(
        store,
        8,
        seed=2,
        workers=1,
        shard_size=8,
        progress=False,
        paths_png=None,
        protocol="dynaguide",
    )
    ds = CubeDataset(store)
    assert ProtocolConfig.from_dict(ds.attrs["protocol"]) == DG
    assert ds.attrs["protocol"]["name"] == "dynaguide"
    np.testing.assert_array_equal(ds.labels, np.arange(8) % 4)
    first = collect_shard(2, 0, 8, protocol="dynaguide")
    np.testing.assert_array_equal(ds.action, first["action"])
    # a store of another protocol is refused without --overwrite
    with pytest.raises(FileExistsError):
        collect(store, 8, seed=2, workers=1, shard_size=8, progress=False, paths_png=None)


def test_collect_cli_has_protocol_flag():
    from ldmg.benchmarks.cubetouch.data.collect import parse
    from ldmg.harness.cli import CliError

    assert parse([]).protocol == "ldmg"
    assert parse(["--protocol", "dynaguide"]).protocol == "dynaguide"
    with pytest.raises(CliError, match="--protocol"):
        parse(["--protocol", "paper"])


# -- chunk alignment ---------------------------------------------------------------------
def test_policy_chunk_starts_one_step_before_the_latest_observation(tmp_path):
    collect(tmp_path / "s.zarr", 4, seed=0, workers=1, shard_size=4, progress=False, paths_png=None)
    ds = CubeDataset(tmp_path / "s.zarr")
    a = ds.episode(0)["action"]
    dg = CubeWindows(ds, obs_horizon=2, action_horizon=16, action_offset=-1).gather(np.arange(3))[
        "action"
    ]
    now = CubeWindows(ds, obs_horizon=2, action_horizon=16).gather(np.arange(3))["action"]
    np.testing.assert_array_equal(dg[0], np.concatenate([a[:1], a[:15]]))  # t-1 < 0 repeats a0
    np.testing.assert_array_equal(dg[2], a[1:17])
    np.testing.assert_array_equal(now[2], a[2:18])
    with pytest.raises(ValueError, match="action_offset"):
        CubeWindows(ds, action_horizon=16, action_offset=-16)


def test_policy_executes_the_protocol_slice():
    from ldmg.models.policy import DiffusionPolicy, PolicyConfig

    tiny = {"down_dims": (16, 32), "n_groups": 4, "step_embed_dim": 16}
    cfg = PolicyConfig(**tiny, **DG.policy_overrides())
    assert (cfg.chunk_start, cfg.action_start, cfg.n_action_steps) == (-1, 1, 14)
    policy = DiffusionPolicy(cfg).eval()
    out = policy.predict_action(torch.zeros(2, 2, 10), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["action"], out["action_pred"][:, 1:15])
    with pytest.raises(ValueError, match="action_start"):
        PolicyConfig(**tiny, action_start=3)  # 3 + 14 > 16
    with pytest.raises(ValueError, match="chunk_start"):
        PolicyConfig(**tiny, chunk_start=1)


def test_classifier_without_k_ignores_k():
    from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier

    torch.manual_seed(0)
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=32, **DG.classifier_overrides()))
    assert clf.config.loss == "softmax_ce" and not hasattr(clf, "k_encoder")
    obs, x = torch.randn(5, 2, 10), torch.randn(5, 16, 2)
    ref = clf(obs, x, torch.zeros(5, dtype=torch.long))
    for k in (torch.tensor(50), torch.full((5,), 99), torch.randint(0, 100, (5,))):
        torch.testing.assert_close(clf(obs, x, k), ref, rtol=0, atol=0)
    with_k = NoisyChunkClassifier(ClassifierConfig(hidden_dim=32))
    assert not torch.equal(
        with_k(obs, x, torch.zeros(5).long()), with_k(obs, x, torch.full((5,), 90))
    )


def test_train_protocol_flag_sets_the_model_choices():
    from ldmg.benchmarks.cubetouch.training import train as cli

    pol = cli.build_config(["policy", "--protocol", "dynaguide"])
    assert (pol.policy.chunk_start, pol.policy.action_start, pol.protocol) == (-1, 1, "dynaguide")
    clf = cli.build_config(["classifier", "--protocol", "dynaguide"])
    c = clf.classifier
    assert (c.chunk_start, c.use_k, c.loss, clf.protocol) == (0, False, "softmax_ce", "dynaguide")
    assert clf.to_dict()["protocol"] == "dynaguide"  # recorded in every checkpoint's config
    # explicit flags win over the protocol
    ce = cli.build_config(["classifier", "--protocol", "dynaguide", "--loss", "ce"])
    assert ce.classifier.loss == "ce" and not ce.classifier.use_k
    plain = cli.build_config(["classifier"])
    assert plain.protocol is None and plain.classifier == dataclasses.replace(
        plain.classifier, **LDMG.classifier_overrides()
    )


# -- guidance ----------------------------------------------------------------------------
def test_mean_negatives_are_dynaguides_objective():
    """Additive guidance with negatives="mean" is grad of log p_t - 1/3 sum_j log p_j."""
    from ldmg.guidance import apply_rule
    from ldmg.sampler import GuidanceConfig
    from ldmg.scorers import ClassifierScorer

    torch.manual_seed(0)
    w = torch.randn(32, 4)
    scorer = ClassifierScorer(lambda x, k, c: torch.tanh(x.reshape(len(x), -1) @ w), 0, [1, 2, 3])
    x = torch.randn(3, 16, 2)
    s = scorer(x, torch.zeros(3).long(), None)
    g = apply_rule("additive", s.f, s.dist, s.dist_grad, DG.negatives)
    xr = x.clone().requires_grad_(True)
    logp = torch.log_softmax(torch.tanh(xr.reshape(3, -1) @ w), -1)
    objective = logp[:, 0] - logp[:, 1:].sum(-1) / 3
    (expected,) = torch.autograd.grad(objective.sum(), xr)
    torch.testing.assert_close(g, expected.reshape(3, -1))
    cfg = GuidanceConfig(rule="additive", **DG.guidance_overrides())
    assert (cfg.negatives, cfg.scale) == ("mean", 0.5)


def test_blockade_sides_measurement():
    from ldmg.benchmarks.cubetouch.data.expert import blockade_sides

    r = blockade_sides(20, seed=0, protocol="dynaguide")
    assert r["draws"] == 20
    assert r["green_side"] + r["yellow_side"] + r["elsewhere"] == pytest.approx(1.0)
    assert r["green_side"] > r["yellow_side"]
