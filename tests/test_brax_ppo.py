"""brax_ppo.py, Playground's Brax PPO in our run format: its batch scaled with the env count,
whole eval intervals, and the deterministic evaluation reaching Brax and config.json."""

import json

import pytest

import brax_ppo


def test_brax_ppo_scales_playgrounds_batch_with_the_env_count():

    import brax_ppo

    config = brax_ppo.scale_envs(brax_ppo.playground_config("FingerSpin"), 256)
    assert (config.num_envs, config.batch_size, config.num_minibatches) == (256, 128, 32)
    assert config.batch_size * config.num_minibatches % config.num_envs == 0  # Brax's condition
    with pytest.raises(ValueError, match="does not scale"):
        brax_ppo.scale_envs(brax_ppo.playground_config("FingerSpin"), 3)


def test_brax_ppo_budget_must_be_whole_eval_intervals_so_it_does_not_overshoot():

    import brax_ppo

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
