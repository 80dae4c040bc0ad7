"""``ldmg cubes reproduce``, ``ldmg cubes show`` and ``ldmg cubes collect`` as typed configs (tyro):
every old
flag parses to the old value, ``--config`` works, a bad value is one line with status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ldmg import cli
from ldmg.benchmarks.cubetouch.data import collect as collect_mod
from ldmg.benchmarks.cubetouch.evaluation import reproduce as cli_reproduce
from ldmg.benchmarks.cubetouch.figures import show


def _one_line(capsys, prog: str, needle: str) -> None:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"{prog}: error:") and needle in err


# -- ldmg cubes reproduce ------------------------------------------------------------------------
def test_reproduce_flags_parse_to_the_old_values():
    d = cli_reproduce.parse([])
    assert (d.runs, d.seed, d.out, d.policy, d.classifier) == (None, 0, Path("results"), None, None)
    assert (d.ablation, d.figures, d.assemble_only, d.shard, d.threads, d.progress) == (
        False,
        True,
        False,
        "0/1",
        0,
        True,
    )
    argv = "--ablation --no-figures --assemble-only --shard 1/3 --no-progress --threads 2"
    argv += " --runs 7 --seed 4 --out o --policy p --classifier c"
    c = cli_reproduce.parse(argv.split())
    assert (c.ablation, c.figures, c.assemble_only, c.shard, c.progress, c.threads) == (
        True,
        False,
        True,
        "1/3",
        False,
        2,
    )
    paths = (c.out, c.policy, c.classifier)
    assert (c.runs, c.seed, paths) == (7, 4, (Path("o"), Path("p"), Path("c")))


def test_reproduce_dispatches_like_the_makefile(monkeypatch):
    seen = []
    monkeypatch.setattr(cli_reproduce, "reproduce_main", lambda a: seen.append(("t", a)) or 0)
    monkeypatch.setattr(cli_reproduce, "ablation_main", lambda a: seen.append(("a", a)) or 0)
    assert (
        cli.main(["cubes", "reproduce"]) == 0
        and cli.main(["cubes", "reproduce", "--ablation"]) == 0
    )
    assert [k for k, _ in seen] == ["t", "a"]
    assert all(isinstance(a, cli_reproduce.ReproduceCommand) for _, a in seen)


def test_reproduce_config_file_and_override(tmp_path):
    spec = {"runs": 3, "seed": 5, "out": str(tmp_path / "r"), "figures": False, "shard": "1/2"}
    (tmp_path / "c.json").write_text(json.dumps({**spec, "ablation": True}))
    c = cli_reproduce.parse(["--config", str(tmp_path / "c.json"), "--runs", "9"])
    assert (c.runs, c.seed, c.out, c.figures, c.shard, c.ablation) == (
        9,
        5,
        tmp_path / "r",
        False,
        "1/2",
        True,
    )


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--runs", "0"], "runs must be >= 1"),
        (["--runs", "x"], "--runs"),
        (["--shard", "3/3"], "shard must be I/N"),
        (["--threads", "-1"], "threads"),
        (["--bogus"], "--bogus"),
    ],
)
def test_reproduce_errors_are_one_line(capsys, flags, needle):
    assert cli.main(["cubes", "reproduce", *flags]) == 2
    _one_line(capsys, "ldmg cubes reproduce", needle)


def test_reproduce_bad_config_is_one_line(tmp_path, capsys):
    (tmp_path / "c.json").write_text(json.dumps({"nope": 1}))
    assert cli.main(["cubes", "reproduce", "--config", str(tmp_path / "c.json")]) == 2
    _one_line(capsys, "ldmg cubes reproduce", "nope")


# -- ldmg cubes show -----------------------------------------------------------------------------
def test_show_flags_config_and_errors(tmp_path, capsys):
    d = show.parse([])
    assert (d.layout, d.out, d.draws, d.seed) == ("cube_blockade", Path("layout.png"), 20, 0)
    c = show.parse(["--layout", "diagonal", "--out", "x.png", "--draws", "3", "--seed", "2"])
    assert (c.layout, c.out, c.draws, c.seed) == ("diagonal", Path("x.png"), 3, 2)
    (tmp_path / "c.json").write_text(json.dumps({"layout": "diagonal", "draws": 2}))
    c = show.parse(["--config", str(tmp_path / "c.json"), "--seed", "1"])
    assert (c.layout, c.draws, c.seed) == ("diagonal", 2, 1)
    for flags, needle in ((["--draws", "x"], "--draws"), (["--draws", "0"], "draws")):
        assert cli.main(["cubes", "show", *flags]) == 2
        _one_line(capsys, "ldmg cubes show", needle)


# -- ldmg cubes collect --------------------------------------------------------------------------
def test_collect_flags_parse_to_the_old_values(tmp_path):
    from ldmg.benchmarks.cubetouch.data.protocol import PROTOCOLS

    d = collect_mod.parse([])
    assert (d.episodes, d.out, d.workers, d.seed, d.protocol, d.shard_size) == (
        100_000,
        Path("data/cubes.zarr"),
        2,
        0,
        "ldmg",
        500,
    )
    assert (d.keep_shards, d.overwrite, d.progress, d.backend, d.paths_png) == (
        False,
        False,
        True,
        "pymunk",
        "auto",
    )
    argv = "--episodes 8 --out s.zarr --workers 3 --seed 4 --protocol dynaguide --shard-size 4"
    argv += " --keep-shards --overwrite --no-progress --backend vector"
    c = collect_mod.parse([*argv.split(), "--paths-png", ""])
    assert (c.episodes, c.out, c.workers, c.seed, c.protocol, c.shard_size) == (
        8,
        Path("s.zarr"),
        3,
        4,
        "dynaguide",
        4,
    )
    assert (c.keep_shards, c.overwrite, c.progress, c.backend, c.paths_png) == (
        True,
        True,
        False,
        "vector",
        "",
    )
    # The choices are the library's.
    import typing

    hints = typing.get_type_hints(collect_mod.CollectCommand)
    assert set(typing.get_args(hints["protocol"])) == set(PROTOCOLS)
    assert typing.get_args(hints["backend"]) == collect_mod.BACKENDS
    (tmp_path / "c.json").write_text(json.dumps({"episodes": 12, "backend": "vector"}))
    c = collect_mod.parse(["--config", str(tmp_path / "c.json"), "--episodes", "16"])
    assert (c.episodes, c.backend) == (16, "vector")


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--protocol", "paper"], "--protocol"),
        (["--backend", "nope"], "--backend"),
        (["--episodes", "x"], "--episodes"),
        (["--episodes", "6"], "multiple of 4"),
    ],
)
def test_collect_errors_are_one_line(tmp_path, capsys, flags, needle):
    assert cli.main(["cubes", "collect", "--out", str(tmp_path / "x.zarr"), *flags]) == 2
    _one_line(capsys, "ldmg cubes collect", needle)


# -- --help --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name, flags",
    [
        ("reproduce", ("--no-figures", "--assemble-only", "--shard", "--ablation", "--config")),
        ("show", ("--layout", "--draws", "--config")),
        ("collect", ("--shard-size", "--keep-shards", "--paths-png", "--no-progress", "--config")),
    ],
)
def test_help(capsys, name, flags):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["cubes", name, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for flag in flags:
        assert flag in out


# -- ldmg cubes train ----------------------------------------------------------------------------
def test_train_defaults_are_the_configs_and_flags_override():
    from ldmg.benchmarks.cubetouch.training import train as train_cli
    from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig

    p, c = train_cli.parse(["policy"]), train_cli.parse(["classifier"])
    assert p.train == TrainPolicyConfig() and c.train == TrainClassifierConfig()
    assert (p.resume, p.config, c.resume) == (False, None, False)
    p = train_cli.parse(["policy", "--steps", "7", "--kernel-size", "3", "--resume"])
    assert (p.train.steps, p.train.policy.kernel_size, p.resume) == (7, 3, True)


def test_train_keeps_the_old_spellings():
    """The two command lines of the running DynaGuide-protocol trainings, and every old
    flag whose generated name differs."""
    import dataclasses

    from ldmg.benchmarks.cubetouch.data.protocol import apply_protocol
    from ldmg.benchmarks.cubetouch.training import train as train_cli
    from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig

    common = "--protocol dynaguide --data D --out O --lr 1e-3 --warmup-steps 500 --eval-every"
    common += " 1000 --checkpoint-every 1000 --seed 0 --threads 1 --no-progress"
    pol = "policy --steps 10000 --batch-size 128 --down-dims 32,64,128 " + common
    clf = "classifier --steps 15000 --batch-size 256 --hidden-dim 512 --val-windows 10000 "
    p, c = train_cli.build_config(pol.split()), train_cli.build_config((clf + common).split())
    same = {"data": "D", "out": "O", "lr": 1e-3, "warmup_steps": 500, "eval_every": 1000}
    same |= {"checkpoint_every": 1000, "seed": 0, "num_threads": 1, "progress": False}
    base = apply_protocol(TrainPolicyConfig(), "dynaguide")
    policy = dataclasses.replace(base.policy, down_dims=(32, 64, 128))
    assert p == dataclasses.replace(base, **same, steps=10000, batch_size=128, policy=policy)
    base = apply_protocol(TrainClassifierConfig(), "dynaguide")
    model = dataclasses.replace(base.classifier, hidden_dim=512)
    expected = dataclasses.replace(
        base, **same, steps=15000, batch_size=256, val_windows=10000, classifier=model
    )
    assert c == expected
    c = train_cli.build_config(["classifier", "--no-k", "--obs-only", "--no-ema", "--loss", "ce"])
    assert (c.classifier.use_k, c.classifier.use_chunk, c.use_ema, c.classifier.loss) == (
        False,
        False,
        False,
        "ce",
    )
    p = train_cli.build_config(["policy", "--no-ema", "--threads", "3", "--down-dims", "16", "32"])
    assert (p.use_ema, p.num_threads, p.policy.down_dims) == (False, 3, (16, 32))
    assert train_cli.build_config(["policy", "--down-dims=16,32"]).policy.down_dims == (16, 32)


def test_train_config_file_then_protocol_then_flags(tmp_path):
    from ldmg.benchmarks.cubetouch.training import train as train_cli
    from ldmg.training.config import TrainClassifierConfig

    cfg = TrainClassifierConfig(steps=11, patience=3)
    (tmp_path / "c.json").write_text(json.dumps(cfg.to_dict()))
    argv = ["classifier", "--config", str(tmp_path / "c.json"), "--protocol", "dynaguide"]
    c = train_cli.build_config([*argv, "--patience", "5"])
    assert (c.steps, c.patience, c.classifier.loss, c.protocol) == (
        11,
        5,
        "softmax_ce",
        "dynaguide",
    )
    assert train_cli.build_config(argv[:3]) == cfg


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["policy", "--lr", "-1"], "--lr: lr must be"),
        (["policy", "--steps", "x"], "--steps"),
        (["classifier", "--loss", "bad"], "--loss: loss must be one of"),
        (["policy", "--obs-only"], "--obs-only"),
        (["policy", "--protocol", "nope"], "--protocol: invalid choice"),
        (["policy", "--down-dims", "32,64,x"], "--down-dims"),
        (["nope"], "choose policy or classifier"),
        (["policy", "--config", "/no/such.json"], "--config"),
    ],
)
def test_train_errors_are_one_line(capsys, flags, needle):
    assert cli.main(["cubes", "train", *flags]) == 2
    _one_line(capsys, "ldmg cubes train", needle)


def test_train_resume_without_a_checkpoint_is_one_line(tmp_path, capsys):
    assert cli.main(["cubes", "train", "policy", "--out", str(tmp_path / "r"), "--resume"]) == 2
    _one_line(capsys, "ldmg cubes train", "--resume")


# -- ldmg cubes conditions -----------------------------------------------------------------------
def test_conditions_flags_config_and_errors(tmp_path, capsys):
    import typing

    from ldmg.benchmarks.cubetouch.scorers.latent import conditions_cli as cc
    from ldmg.benchmarks.cubetouch.scorers.latent.encoder import PHIS
    from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES

    d = cc.parse(["--layout", "diagonal"])
    assert d == cc.ConditionsCommand(layout="diagonal")
    assert (d.outcome, d.n, d.seed, d.tries, d.out, d.png, d.phi, d.encoder) == (
        (),
        20,
        0,
        10,
        None,
        None,
        None,
        None,
    )
    c = cc.parse(
        [
            "--layout",
            "x",
            "--outcome",
            "blue",
            "--outcome",
            "red",
            "--n",
            "3",
            "--phi",
            "image",
            "--out",
            "o.json",
        ]
    )
    assert (c.outcome, c.n, c.phi, c.out) == (("blue", "red"), 3, "image", Path("o.json"))
    (tmp_path / "c.json").write_text(json.dumps({"layout": "diagonal", "n": 4, "outcome": ["red"]}))
    c = cc.parse(["--config", str(tmp_path / "c.json"), "--seed", "2"])
    assert (c.layout, c.n, c.outcome, c.seed) == ("diagonal", 4, ("red",), 2)
    hints = typing.get_type_hints(cc.ConditionsCommand)
    assert typing.get_args(typing.get_args(hints["outcome"])[0]) == CUBE_NAMES  # the choices
    assert typing.get_args(typing.get_args(hints["phi"])[0]) == PHIS
    for flags, needle in (
        ([], "--layout"),
        (["--layout", "x", "--n", "0"], "--n: n must be >= 1"),
        (["--layout", "x", "--outcome", "pink"], "--outcome: invalid choice"),
    ):
        assert cli.main(["cubes", "conditions", *flags]) == 2
        _one_line(capsys, "ldmg cubes conditions", needle)


# -- the executor flags of ldmg cubes reproduce and the latent study -----------------------------
def test_reproduce_and_study_take_the_executor_flags_of_eval(tmp_path, capsys):
    from ldmg.benchmarks.cubetouch.evaluation import evaluate as cli_eval
    from ldmg.harness.executors import ExecutorOptions
    from ldmg.studies import latent as study

    e = cli_eval.parse(["--layout", "diagonal", "--out", "o"])
    for parse in (cli_reproduce.parse, study.parse):
        d = parse([])
        assert d.execution == ExecutorOptions() == ExecutorOptions("local", 2, None)
        assert e.execution == d.execution  # eval's: one declaration, ExecutorOptions
        argv = ["--executor", "ray", "--workers", "3", "--address", "127.0.0.1:6379"]
        assert parse(argv).execution == ExecutorOptions("ray", 3, "127.0.0.1:6379")
        (tmp_path / "c.json").write_text(json.dumps({"execution": {"executor": "ray"}}))
        c = parse(["--config", str(tmp_path / "c.json"), "--workers", "5"])
        assert c.execution == ExecutorOptions("ray", 5, None)
    assert cli_reproduce.parse(["--ablation", "--executor", "ray"]).ablation
    for flags, needle in (
        (["--executor", "dask"], "--executor: invalid choice"),
        (["--workers", "0"], "--workers: workers must be in [1, 4096]"),
        (["--workers", "x"], "--workers"),
    ):
        assert cli.main(["cubes", "reproduce", *flags]) == 2
        _one_line(capsys, "ldmg cubes reproduce", needle)
        assert study.main(flags) == 2
        _one_line(capsys, study.PROG, needle)


# -- ldmg study latent -----------------------------------------------------
def test_study_flags_config_and_errors(tmp_path, capsys):
    from ldmg.studies import latent as study

    d = study.parse([])
    assert d == study.StudyCommand()
    assert (d.runs, d.seed, d.out, d.part, d.horizon, d.shard, d.threads) == (
        200,
        0,
        Path("results/latent"),
        "all",
        400,
        "0/1",
        1,
    )
    assert (d.modes, d.layouts) == (",".join(study.MODES), ",".join(study.LAYOUTS))
    assert (d.assemble_only, d.figure, d.progress) == (False, True, True)
    argv = ["--runs", "3", "--part", "main", "--modes", "classifier", "--methods", "none,ldmg"]
    argv += ["--assemble-only", "--no-figure", "--no-progress", "--shard", "1/2"]
    c = study.parse(argv)
    assert (c.runs, c.part, c.modes, c.methods, c.assemble_only, c.figure, c.progress) == (
        3,
        "main",
        "classifier",
        "none,ldmg",
        True,
        False,
        False,
    )
    (tmp_path / "c.json").write_text(json.dumps({"runs": 4, "horizon": 20, "part": "sigma"}))
    c = study.parse(["--config", str(tmp_path / "c.json"), "--runs", "9"])
    assert (c.runs, c.horizon, c.part) == (9, 20, "sigma")
    for flags, needle in (
        (["--runs", "0"], "--runs: runs must be >= 1"),
        (["--part", "x"], "--part: invalid choice"),
        (["--modes", "nope"], "--modes: unknown"),
        (["--shard", "2/2"], "shard must be I/N"),
        (["--horizon", "x"], "--horizon"),
    ):
        assert study.main(flags) == 2
        _one_line(capsys, study.PROG, needle)


# -- the python -m commands ----------------------------------------------------------------
def _modules():
    from ldmg.bench import backends as vector
    from ldmg.bench import render as perf_render
    from ldmg.bench import rollouts as perf
    from ldmg.bench import rules
    from ldmg.benchmarks.cubetouch.data import expert
    from ldmg.benchmarks.cubetouch.training import latent as latent_train
    from ldmg.benchmarks.cubetouch.training import latent_heldout as heldout
    from ldmg.benchmarks.cubetouch.training import report as training_report

    req = ["--dynamics", "d", "--latent-cache", "c"]
    # (module, leading argv, the command class, required fields, a flag and its value)
    return [
        (perf, [], perf.PerfCommand, {}, ("--runs", "7"), ("--runs", "0")),
        (perf_render, [], perf_render.PerfRenderCommand, {}, ("--size", "16"), ("--size", "0")),
        (vector, [], vector.VectorCheckCommand, {}, ("--num-envs", "5"), ("--num-envs", "x")),
        (expert, [], expert.ExpertCommand, {}, ("--layouts", "3"), ("--protocol", "x")),
        (rules, [], rules.RulesBenchCommand, {}, ("--batch", "4"), ("--min-run-time", "0")),
        (heldout, req, heldout.HeldoutCommand, {"dynamics": Path("d"), "latent_cache": Path("c")},
         ("--val-windows", "9"), ("--ks", "0,x")),
        (training_report, ["policy"], training_report.PolicyReportCommand, {},
         ("--runs", "3"), ("--substeps", "0")),
        (training_report, ["classifier", "--classifier", "a=b"],
         training_report.ClassifierReportCommand, {"classifier": ("a=b",)},
         ("--windows", "5"), ("--windows", "-1")),
        (latent_train, ["all"], latent_train.AllCommand, {}, ("--threads", "1"),
         ("--phis", "nope")),
    ]  # fmt: skip


@pytest.mark.parametrize("i", range(9))
def test_python_m_commands_parse_config_and_fail_in_one_line(i, tmp_path, capsys):
    import dataclasses

    mod, lead, cls, req, (flag, value), (bad, bad_value) = _modules()[i]
    d = mod.parse(list(lead))
    assert d == cls(**req)  # the defaults are the config's
    name = flag.lstrip("-").replace("-", "_")
    c = mod.parse([*lead, flag, value])
    assert getattr(c, name) == type(getattr(d, name))(value)
    assert dataclasses.replace(c, **{name: getattr(d, name)}) == d  # only that flag moved
    (tmp_path / "c.json").write_text(json.dumps({name: type(getattr(d, name))(value)}))
    assert (
        getattr(mod.parse([*lead, "--config", str(tmp_path / "c.json")]), name) == c.__dict__[name]
    )
    assert mod.main([*lead, bad, bad_value]) == 2
    _one_line(capsys, mod.PROG, bad)
    assert mod.main([*lead, "--bogus"]) == 2
    _one_line(capsys, mod.PROG, "--bogus")


def test_heldout_keeps_comma_separated_ks_and_expert_no_checks():
    from ldmg.benchmarks.cubetouch.data import expert
    from ldmg.benchmarks.cubetouch.data.protocol import PROTOCOLS
    from ldmg.benchmarks.cubetouch.training import latent_heldout as heldout

    argv = ["--dynamics", "d", "--latent-cache", "c", "--ks", "0,50"]
    assert heldout.parse(argv).ks == (0, 50)
    assert heldout.parse([*argv[:4], "--ks", "10", "20"]).ks == (10, 20)
    assert expert.parse(["--no-checks", "--blockade"]) == expert.ExpertCommand(
        checks=False, blockade=True
    )
    import typing

    hints = typing.get_type_hints(expert.ExpertCommand)
    assert set(typing.get_args(hints["protocol"])) == set(PROTOCOLS)


def test_eval_reads_the_executor_keys_of_older_config_files(tmp_path):
    """results.json's config["cli"] held executor, workers and address at the top level
    before they moved into ExecutorOptions; such a file still gives the same run."""
    from ldmg.benchmarks.cubetouch.evaluation import evaluate as cli_eval
    from ldmg.harness.executors import ExecutorOptions

    old = {"layout": ["diagonal"], "out": "o", "executor": "ray", "workers": 3, "address": None}
    (tmp_path / "c.json").write_text(json.dumps(old))
    c = cli_eval.parse(["--config", str(tmp_path / "c.json")])
    assert c.execution == ExecutorOptions("ray", 3, None) and c.layout == ("diagonal",)
    assert cli_eval.parse(["--config", str(tmp_path / "c.json"), "--workers", "4"]).execution == (
        ExecutorOptions("ray", 4, None)
    )


def test_perf_denoiser_ratio_times_both_batch_sizes():
    from ldmg.bench.rollouts import denoiser_ratio
    from ldmg.models.policy import DiffusionPolicy, PolicyConfig

    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4))
    d = denoiser_ratio(policy.eval(), 6, min_run_time=0.05)
    assert d["batch"] == 6 and d["t1_s"] > 0 and d["tbatch_s"] > 0
    assert d["per_sample_ratio"] == pytest.approx(d["t1_s"] * 6 / d["tbatch_s"])


def test_perf_denoiser_op_shares_sum_to_one_and_bound_the_conv_ceiling():
    from ldmg.bench.rollouts import denoiser_ratio
    from ldmg.models.policy import DiffusionPolicy, PolicyConfig

    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4))
    d = denoiser_ratio(policy.eval(), 6, min_run_time=0.05)
    sh = d["shares"]
    assert set(sh) == {"conv", "mish", "group_norm", "other"}
    assert sum(sh.values()) == pytest.approx(1.0)
    assert 0 < sh["conv"] < 1 and sh["mish"] > 0 and sh["group_norm"] > 0
    # the convolutions are part of the batched call, so dropping the rest can only gain
    assert d["conv_ceiling"] == pytest.approx(d["per_sample_ratio"] / sh["conv"])
    assert d["conv_ceiling"] > d["per_sample_ratio"]
