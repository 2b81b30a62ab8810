"""bench.py runs end to end at its CPU smoke size and writes its table as JSON (no timing
asserted)."""

import json

import jax

import bench


def test_bench_tiny_writes_every_section(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--tiny", "--task", "CartpoleSwingup", "--profile", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["env_only"]["sps"] > 0 and report["env_only_lockstep"]["sps"] > 0
    assert report["reset_cost"]["reset_in_steps"] > 0
    assert set(report["network"]) == {
        "TruKAN-Fixed",
        "TruKAN-Learnable",
        "KAN",
        "SineKAN",
        "TruKAN per-output",
        "MLP h=180 ->42",
        "MLP h=163 ->1",
    }
    policies = [row for name, row in report["network"].items() if name != "MLP h=163 ->1"]
    assert all(abs(row["params"] / 50_000 - 1) < 0.05 for row in policies), "the policy budget"
    assert report["network"]["MLP h=180 ->42"]["x_mlp"] == 1.0  # each ratio is to this one
    for row in report["network"].values():
        assert row["ms_p10"] <= row["ms"] <= row["ms_p90"]
    profile = report["profile"]
    assert {
        "SineKAN, forward only",
        "SineKAN, jnp.sin",
        "TruKAN-Fixed, no LayerNorm",
        "KAN, forward only",
    } <= set(profile) and profile["MLP h=180 ->42"]["x_mlp"] == 1.0
    assert bench.rpo_sinekan.sine is not jax.numpy.sin  # the profile's variants are copies
    table = capsys.readouterr().out
    assert "env only (as training)" in table and "MLP h=180 ->42 (net only)" in table
    assert "profile: SineKAN, frequencies' gradient stopped" in table
    # --resume on the same device, task and size keeps what was measured instead of redoing it
    assert bench.main(["--tiny", "--task", "CartpoleSwingup", "--out", str(out), "--resume"]) == 0
    assert json.loads(out.read_text()) == report
    assert "env_only: kept from" in capsys.readouterr().out
