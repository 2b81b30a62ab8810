"""bench.py runs end to end at its CPU smoke size and writes its table as JSON (no timing asserted)."""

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


def test_brax_ppo_scales_playgrounds_batch_with_the_env_count():
    import brax_ppo
    import pytest

    config = brax_ppo.scale_envs(brax_ppo.playground_config("FingerSpin"), 256)
    assert (config.num_envs, config.batch_size, config.num_minibatches) == (256, 128, 32)
    assert config.batch_size * config.num_minibatches % config.num_envs == 0  # Brax's condition
    with pytest.raises(ValueError, match="does not scale"):
        brax_ppo.scale_envs(brax_ppo.playground_config("FingerSpin"), 3)


def test_brax_ppo_budget_must_be_whole_eval_intervals_so_it_does_not_overshoot():
    import brax_ppo
    import pytest

    config = brax_ppo.scale_envs(brax_ppo.playground_config("FingerSpin"), 128)
    # 64 x 30 x 32 = 61,440 steps per update, 10 resets (update blocks) per eval
    assert brax_ppo.eval_interval(config, 1_228_800, 614_400) == 614_400
    assert brax_ppo.eval_interval(config, 1_228_800, 100_000) == 614_400
    assert brax_ppo.eval_interval(config, 1_228_800, 1_300_000) == 1_228_800
    with pytest.raises(ValueError, match=r"not a whole number .* \(e\.g\. 1,228,800, or a small"):
        brax_ppo.eval_interval(config, 1_000_000, 614_400)
    assert brax_ppo.training_sps({"training/sps": 5000.0}, config) == 500.0


def test_brax_ppo_deterministic_eval_reaches_brax_and_config_json(tmp_path, monkeypatch):
    """--deterministic-eval hands Brax's own deterministic_eval to ppo.train (the default,
    Playground's, samples the policy) and config.json records it; training is stubbed."""
    import brax_ppo

    seen = []
    monkeypatch.setattr(brax_ppo, "run", lambda task, config, log, seed: seen.append(config))
    monkeypatch.setattr(brax_ppo.common, "plot_learning_curve", lambda run_dir: None)
    for flags, name in (([], "sampled"), (["--deterministic-eval"], "mean")):
        run_dir = tmp_path / name
        assert (
            brax_ppo.main(
                [
                    "--task",
                    "PointMass",
                    "--num-envs",
                    "64",
                    "--total-steps",
                    "307200",
                    "--eval-every",
                    "307200",
                    "--run-dir",
                    str(run_dir),
                    *flags,
                ]
            )
            == 0
        )
        assert json.loads((run_dir / "config.json").read_text())["deterministic_eval"] == bool(
            flags
        )
    assert [config.deterministic_eval for config in seen] == [False, True]
