"""bench.py runs end to end at its CPU smoke size and writes its table as JSON (no timing
asserted)."""

import json

import chex
import jax
import jax.numpy as jnp

import bench
import common
from conftest import SMALL_RUN


def test_bench_tiny_writes_every_section(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--tiny", "--task", "CartpoleSwingup", "--profile", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["env_only"]["sps"] > 0 and report["env_only_lockstep"]["sps"] > 0
    assert report["reset_cost"]["reset_in_steps"] > 0
    kans = ("TruKAN-Fixed", "TruKAN-Learnable", "KAN", "SineKAN")
    assert set(report["network"]) == {
        *kans,
        *(f"{name}, tuned" for name in kans),  # --preset tuned's network flags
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
        "SineKAN, batch first",
        "TruKAN-Fixed, no LayerNorm",
        "TruKAN-Fixed, x^0 as a column of ones",
        "KAN, forward only",
        "TruKAN-Learnable, tuned, knots' gradient stopped",
        "TruKAN-Fixed, first layer's LayerNorm frozen",
        "TruKAN-Learnable, first layer's LayerNorm and knots frozen",
    } <= set(profile) and profile["MLP h=180 ->42"]["x_mlp"] == 1.0
    assert bench.rpo_sinekan.sine is not jax.numpy.sin  # the profile's variants are copies
    table = capsys.readouterr().out
    assert "env only (as training)" in table and "MLP h=180 ->42 (net only)" in table
    assert "profile: SineKAN, frequencies' gradient stopped" in table
    # --resume on the same device, task and size keeps what was measured instead of redoing it
    assert bench.main(["--tiny", "--task", "CartpoleSwingup", "--out", str(out), "--resume"]) == 0
    assert json.loads(out.read_text()) == report
    assert "env_only: kept from" in capsys.readouterr().out


def test_vs_brax_compares_the_training_rate_and_the_wall_time_of_both_runs(tmp_path):
    # two finished runs as versus_brax reads them: ours logs train_seconds per chunk (3 seeds
    # would multiply), Brax PPO its training env steps/s per eval
    ours, brax = tmp_path / "ours", tmp_path / "brax"
    for path, model in ((ours, "MLP"), (brax, "Brax-PPO")):
        path.mkdir()
        (path / "config.json").write_text(json.dumps({"task": "PointMass", "model": model}))
    for steps, seconds in ((0, 0.0), (1000, 0.5), (2000, 0.25)):
        common.append_metrics(
            ours, {"seed": 0, "env_steps": steps, "eval_return_mean": 1.0, "train_seconds": seconds}
        )
    for steps, sps in ((0, 0.0), (2000, 1000.0)):
        common.append_metrics(
            brax, {"seed": 0, "env_steps": steps, "eval_return_mean": 1.0, "sps": sps}
        )
    # ours: 2000 and 4000 steps/s, median 3000
    assert bench.run_summary(ours, 60.0) == {"train_sps": 3000.0, "wall_s": 60.0}
    assert bench.run_summary(brax, 90.0) == {"train_sps": 1000.0, "wall_s": 90.0}


def test_tuned_trainers_rate_each_model_against_the_mlp_in_turns(monkeypatch):
    # two of the models, one batch per chunk: the section's shape, not its speed
    monkeypatch.setattr(bench, "MODELS", {k: bench.MODELS[k] for k in ("TruKAN-Fixed", "MLP")})
    monkeypatch.setattr(bench, "TUNED_ITERATIONS", 1)
    rates = bench.tuned_trainer_rates(("PointMass",), repeats=2)
    assert set(rates) == {"PointMass"} and set(rates["PointMass"]) == {"TruKAN-Fixed", "MLP"}
    assert rates["PointMass"]["MLP"]["x_mlp_rate"] == 1.0
    assert all(row["sps"] > 0 and row["x_mlp_rate"] > 0 for row in rates["PointMass"].values())
    assert rates["PointMass"]["MLP"]["net_x_mlp"] == 1.0
    assert all(row["net_ms"] > 0 for row in rates["PointMass"].values())


def test_the_profiles_batch_first_sinekan_is_sinekans_network():
    """The profile's `SineKAN, batch first` row times the network rpo_sinekan computes."""
    cfg = bench.rpo_sinekan.Config(task="walk")
    params = bench.rpo_sinekan.init_network(jax.random.PRNGKey(0), 7, 4, 9, cfg)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 16, 7))
    chex.assert_trees_all_close(
        bench.sinekan_batch_first(params, x, cfg),
        bench.rpo_sinekan.apply_network(params, x, cfg),
        rtol=1e-5,
        atol=1e-6,
    )


def test_the_profiles_frozen_first_layer_stops_only_its_layernorm_and_knots():
    """`first layer's LayerNorm (and knots) frozen` computes TruKAN's network; its gradient is
    autodiff's but zero for the first layer's LayerNorm and knots."""
    cfg = bench.rpo_trukan.Config(task="walk", learnable_knots=True)
    params = bench.rpo_trukan.init_network(jax.random.PRNGKey(0), 7, 4, 9, cfg)
    x = jax.random.normal(jax.random.PRNGKey(1), (16, 7))
    frozen, plain = (
        bench.loss_gradient(lambda p, x, f=f: f(p, x, cfg))
        for f in (bench.trukan_first_layer_frozen, bench.rpo_trukan.apply_network)
    )
    chex.assert_trees_all_close(
        bench.trukan_first_layer_frozen(params, x, cfg),
        bench.rpo_trukan.apply_network(params, x, cfg),
    )
    got, want = frozen(params, x), plain(params, x)
    stopped = {"ln_scale", "ln_bias", "knot_logits"}
    assert stopped <= set(got["layer0"])
    for name in stopped:
        chex.assert_trees_all_close(got["layer0"][name], jnp.zeros_like(want["layer0"][name]))
        assert float(jnp.abs(want["layer0"][name]).max()) > 0  # autodiff's is not zero
    want["layer0"] = {n: leaf for n, leaf in want["layer0"].items() if n not in stopped}
    got["layer0"] = {n: leaf for n, leaf in got["layer0"].items() if n not in stopped}
    chex.assert_trees_all_close(got, want, rtol=1e-6, atol=1e-7)


def test_the_evaluation_batch_timing_runs_the_runs_program_at_each_batch():
    trainer = bench.rpo_trukan.make_train(bench.rpo_trukan.Config(**SMALL_RUN, hidden=4))
    seconds = bench.evaluation_batch_seconds(trainer, (1, 3), repeats=1)
    assert set(seconds) == {"1", "3"} and all(s > 0 for s in seconds.values())


def test_the_table_gives_each_evaluation_batchs_share_of_a_chunk(capsys):
    # one evaluation of 9 s at half a chunk's wall time: 9 s of training a chunk; a batch of 8
    # in 10.4 s is 1.3 s an evaluation, 1.3 / (9 + 1.3) = 13% of a chunk
    phases = {"collect_ms": 300.0, "learn_ms": 6.0, "eval_s": 9.0, "eval_share": 0.5}
    phases |= {"sps_with_eval": 1.0, "eval_batch_s": {"1": 9.0, "8": 10.4}}
    report = {"device": "cpu", "task": "PointMass", "num_envs": 8, "phases": phases}
    bench.print_table(report | {"env_only": {"sps": 100.0, "compile_s": 1.0}})
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.endswith(
        "1: 9.0 s (9.0 s each, 50% of a chunk), 8: 10.4 s (1.3 s each, 13% of a chunk)"
    )
