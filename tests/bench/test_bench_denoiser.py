"""ldmg bench denoiser on a tiny model (a few seconds): the report and its JSON, and the
FLOP count it divides by."""

from __future__ import annotations

import json

import pytest
import torch

from ldmg import cli
from ldmg.bench import denoiser
from ldmg.models import DiffusionPolicy, PolicyConfig, save_checkpoint


@pytest.fixture
def tiny(tmp_path):
    torch.manual_seed(0)
    cfg = PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)
    return save_checkpoint(tmp_path / "tiny", DiffusionPolicy(cfg), cfg)


def test_bench_denoiser_writes_its_report(tiny, tmp_path, capsys):
    out = tmp_path / "r" / "bench"
    argv = ["bench", "denoiser", "--policy", str(tiny), "--batches", "1", "4", "--rounds", "1"]
    argv += ["--min-run-time", "0.01", "--rollout-runs", "0", "--out", str(out)]
    argv += ["--contention", "--busy", "0", "--placement-batch", "4"]
    assert cli.main(argv) == 0
    r = json.loads(out.with_suffix(".json").read_text())
    md = out.with_suffix(".md").read_text()
    assert md.strip() in capsys.readouterr().out
    assert set(r["paths"]) == {
        "today (eager)",
        "fast (channels-last matmul)",
        "TorchScript trace + freeze",
        "fast's matrix products alone (a bound)",
    }
    assert r["mflop_per_sample"] > 0 and r["gemm"]["gflops"] > 0
    for name, per in r["paths"].items():
        assert set(per) == {"1", "4"}
        for v in per.values():
            assert v["ms"] > 0 and v["fraction_of_gemm"] > 0
            diff = v["max_abs_diff_to_today"]
            assert diff is None if "alone" in name else diff < 1e-4
    assert r["paths"]["today (eager)"]["4"]["max_abs_diff_to_today"] == 0.0
    assert abs(sum(v for k, v in r["op_split"].items() if k != "batch") - 1) < 1e-6
    m = r["machine_before"]
    assert len(m["loadavg"]) == 3 and m["torch"] == torch.__version__ and m["cpu"]
    assert r["threads"] == 1 and "load average" in md and "GFLOP/s" in md
    c = r["contention"]
    assert set(c["default wait policy"]) == {"1", "2"} and set(c["OMP_WAIT_POLICY=PASSIVE"]) == {
        "2"
    }
    assert "OMP_WAIT_POLICY=PASSIVE" in md


def test_flops_per_sample_is_the_conv_and_linear_count(tiny):
    """2 FLOPs per multiply-add of every convolution, transposed convolution and linear
    layer, counted here from the layers' shapes with forward hooks."""
    policy = denoiser.load_policy(tiny)
    count = [0]

    def hook(mod, inp, out):
        if isinstance(mod, torch.nn.Linear):
            count[0] += 2 * out.shape[0] * mod.in_features * mod.out_features
        elif isinstance(mod, torch.nn.ConvTranspose1d):
            cin, cout, k = mod.weight.shape
            count[0] += 2 * inp[0].shape[0] * inp[0].shape[2] * cin * cout * k
        elif isinstance(mod, torch.nn.Conv1d):
            cout, cin, k = mod.weight.shape
            count[0] += 2 * out.shape[0] * out.shape[2] * cin * cout * k

    handles = [m.register_forward_hook(hook) for m in policy.unet.modules()]
    args = denoiser.denoise_inputs(policy, 5)
    with torch.no_grad():
        policy.unet(*args)
    for h in handles:
        h.remove()
    assert denoiser.flops_per_sample(policy.unet, args) == count[0] / 5
    assert (
        denoiser.flops_per_sample(policy.unet, denoiser.denoise_inputs(policy, 2)) == count[0] / 5
    )


def test_bench_denoiser_rejects_bad_flags(capsys):
    assert cli.main(["bench", "denoiser", "--batches", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ldmg bench denoiser: error:") and "batches" in err
