"""common.py: env wrapper, evaluator, run directory, checkpoints, plot, bad input."""

import ast
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import analyze
import common
import rpo_kan
import rpo_mlp
import rpo_sinekan
import rpo_trukan


def test_env_outputs_have_the_documented_shapes_and_dtypes(cartpole):
    env, reset, step = cartpole
    state, obs = reset(jax.random.PRNGKey(0))
    chex.assert_shape(obs, (4, env.obs_size))
    state, out = step(state, jnp.zeros((4, env.action_size)))
    chex.assert_shape([out.obs, out.final_obs], (4, env.obs_size))
    chex.assert_shape(
        [out.reward, out.terminated, out.truncated, out.episode_return, out.episode_length], (4,)
    )
    assert out.obs.dtype == jnp.float32 and out.reward.dtype == jnp.float32
    assert out.terminated.dtype == jnp.bool_ and out.truncated.dtype == jnp.bool_
    chex.assert_tree_all_finite(out)


def test_episode_hitting_the_time_limit_is_truncated_and_restarts_from_a_fresh_reset(cartpole):
    env, reset, step = cartpole
    state, _ = reset(jax.random.PRNGKey(1))
    action = jnp.full((4, env.action_size), 0.3)
    rewards = []
    for _ in range(999):  # the compiled step again (a scan of it would compile anew)
        state, out = step(state, action)
        assert not out.truncated.any() and not out.terminated.any()
        rewards.append(out.reward)
    np.testing.assert_array_equal(state.t, 999)

    # The pool's fresh starts were env.reset with keys split from the key the reset left.
    _, pool_key = jax.random.split(jax.random.split(jax.random.PRNGKey(1), 3)[0])
    expected = jax.jit(jax.vmap(env.env.reset))(jax.random.split(pool_key, env.pool_size))
    expected = jax.tree_util.tree_map(lambda x: x[:4], expected)  # the first four finishers
    state, out = step(state, action)
    assert out.truncated.all() and not out.terminated.any()
    np.testing.assert_array_equal(out.episode_length, 1000)
    np.testing.assert_allclose(out.episode_return, np.sum(rewards, 0) + out.reward, rtol=1e-5)
    np.testing.assert_array_equal(state.t, 0)
    np.testing.assert_array_equal(state.episode_return, 0.0)
    chex.assert_trees_all_close(out.obs, expected.obs)
    assert not np.allclose(out.final_obs, out.obs), "final_obs must be the pre-reset observation"


def _starts(env, state, steps, refill_every):
    """Step zero actions, refilling every refill_every steps; the obs each env restarts from."""
    step, refill, starts = jax.jit(env.step), jax.jit(env.refill), []
    for i in range(steps):
        state = refill(state) if i % refill_every == 0 else state
        state, out = step(state, jnp.zeros((env.num_envs, env.action_size)))
        done = np.asarray(out.truncated | out.terminated)
        starts += [(int(n), np.asarray(out.obs[n])) for n in np.flatnonzero(done)]
    return starts


def test_every_restart_is_a_fresh_random_reset_used_once():
    env = common.make_env("CartpoleSwingup", num_envs=4, episode_length=3, refill_every=4)
    assert env.pool_size == 2 * 4 * 4 // 3 + 1 + 8  # twice the expected finishes per refill, + 8
    state, _ = jax.jit(lambda key: env.reset(key, stagger=True))(jax.random.PRNGKey(3))
    starts = _starts(env, state, 24, refill_every=4)
    assert len(starts) == 4 * 24 // 3
    obs = np.stack([o for _, o in starts])
    assert len(np.unique(obs.round(6), axis=0)) == len(starts), "no start is used twice"
    env0 = [o for n, o in starts if n == 0]
    assert not np.allclose(env0[0], env0[1]), "CartpoleSwingup's reset is random"


def test_more_finishers_than_the_pool_holds_reuse_its_starts_in_order():
    env = common.make_env("CartpoleSwingup", num_envs=4, episode_length=2)
    small = dataclasses.replace(env, pool_size=3)
    state, _ = jax.jit(small.reset)(jax.random.PRNGKey(4))  # lockstep: all four end together
    starts = _starts(small, state, 2, refill_every=2)
    pool_obs = np.asarray(jax.jit(small.refill)(state).pool.obs)  # the first step's refill
    assert [n for n, _ in starts] == [0, 1, 2, 3]
    for (n, o), slot in zip(starts, [0, 1, 2, 0]):  # the fourth finisher takes entry 0 again
        np.testing.assert_allclose(o, pool_obs[slot], rtol=1e-6)


def test_nan_physics_is_a_termination_with_zero_reward(cartpole):
    env, reset, step = cartpole
    state, _ = reset(jax.random.PRNGKey(2))
    bad = state.inner.replace(
        data=state.inner.data.replace(qvel=state.inner.data.qvel.at[0].set(jnp.nan))
    )
    state, out = step(state._replace(inner=bad), jnp.zeros((4, env.action_size)))
    assert bool(out.terminated[0]) and not bool(out.truncated[0])
    assert float(out.reward[0]) == 0.0
    chex.assert_tree_all_finite((out.obs, out.final_obs, out.reward))


@pytest.fixture(scope="module")
def humanoid():
    env = common.make_env("stand", num_envs=2)
    return env, jax.jit(env.reset), jax.jit(env.step)


def test_humanoid_env_matches_the_paper_sizes(humanoid):
    env, reset, step = humanoid
    assert (env.name, env.obs_size, env.action_size) == ("HumanoidStand", 67, 21)
    state, obs = reset(jax.random.PRNGKey(0))
    chex.assert_shape(obs, (2, 67))
    state, out = step(state, jnp.zeros((2, 21)))
    chex.assert_tree_all_finite(out)
    assert 0.0 <= float(out.reward.min()) and float(out.reward.max()) <= 1.0


def test_a_humanoid_checkpoint_holds_only_the_mujoco_state_and_resumes_bit_exactly(
    humanoid, tmp_path
):
    _, reset, step = humanoid
    actions = jax.random.uniform(jax.random.PRNGKey(1), (40, 2, 21), minval=-1, maxval=1)
    state, _ = reset(jax.random.PRNGKey(0))
    for action in actions[:30]:  # fallen onto the floor: contacts and a warm start in play
        state, _ = step(state, action)
    common.save_checkpoint(tmp_path / "ckpt.npz", state, {})
    nbytes = lambda tree: sum(x.nbytes for x in jax.tree_util.tree_leaves(tree))  # noqa: E731
    assert nbytes(common.resume_state(state)) < 0.1 * nbytes(state)
    other, _ = reset(jax.random.PRNGKey(9))
    resumed, _ = common.load_checkpoint(tmp_path / "ckpt.npz", other)
    # The fields left out keep the other state's values, which the next step recomputes.
    assert not np.allclose(resumed.inner.data.xpos, state.inner.data.xpos)
    for action in actions[30:]:  # one compiled program (step) on both: bit for bit
        state, out = step(state, action)
        resumed, resumed_out = step(resumed, action)
        chex.assert_trees_all_equal(resumed_out, out)
    chex.assert_trees_all_equal(resumed, state)


def test_evaluation_is_deterministic_for_a_fixed_key():
    env = common.make_env("CartpoleSwingup", num_envs=8, episode_length=200)
    policy = lambda gain, obs, key: jnp.tanh(gain * obs[:, :1])  # noqa: E731
    evaluate = common.make_evaluator(env, policy)
    first = evaluate(jnp.float32(2.0), jax.random.PRNGKey(3))
    second = evaluate(jnp.float32(2.0), jax.random.PRNGKey(3))
    chex.assert_trees_all_equal(first, second)  # one compiled program run twice: bit for bit
    assert float(first["eval_length_mean"]) == 200.0
    assert (
        float(first["eval_return_min"])
        <= float(first["eval_return_mean"])
        <= float(first["eval_return_max"])
    )
    other = evaluate(jnp.float32(-2.0), jax.random.PRNGKey(3))
    assert float(other["eval_return_mean"]) != float(first["eval_return_mean"])


def test_bad_task_name_lists_the_valid_ones():
    with pytest.raises(
        ValueError, match="unknown task 'humanoid'.*stand, walk, run.*CartpoleSwingup"
    ):
        common.make_env("humanoid", num_envs=1)


def _tree():
    return {
        "a": jnp.arange(6.0).reshape(2, 3),
        "b": (jnp.int32(7), jax.random.PRNGKey(5)),
        "c": {"d": jnp.array([True, False])},
    }


def test_checkpoint_round_trip_is_exact(tmp_path):
    path = tmp_path / "ckpt.npz"
    meta = {"step": 12, "config": {"lr": 1e-3, "task": "walk"}}
    common.save_checkpoint(path, _tree(), meta)
    tree, loaded_meta = common.load_checkpoint(path, _tree())
    chex.assert_trees_all_equal(tree, _tree())
    assert loaded_meta == meta
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.npz"], "no temp files left behind"


def test_truncated_missing_and_mismatched_checkpoints_are_rejected_by_name(tmp_path):
    path = tmp_path / "ckpt.npz"
    common.save_checkpoint(path, _tree(), {})
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(common.CheckpointError, match="cut.npz.*truncated or corrupt"):
        common.load_checkpoint(cut, _tree())
    with pytest.raises(common.CheckpointError, match="nothere.npz does not exist"):
        common.load_checkpoint(tmp_path / "nothere.npz", _tree())
    wrong_shape = {**_tree(), "a": jnp.zeros((3, 2))}
    with pytest.raises(common.CheckpointError, match=r"ckpt.npz: leaf \['a'\]"):
        common.load_checkpoint(path, wrong_shape)
    with pytest.raises(common.CheckpointError, match="different tree"):
        common.load_checkpoint(path, {"a": jnp.zeros((2, 3))})


def test_overwriting_a_checkpoint_keeps_a_loadable_file(tmp_path):
    path = tmp_path / "ckpt.npz"
    common.save_checkpoint(path, _tree(), {"step": 1})
    common.save_checkpoint(path, _tree(), {"step": 2})
    assert common.load_checkpoint(path, _tree())[1] == {"step": 2}


def test_run_dir_is_created_once_and_metrics_round_trip(tmp_path):
    run_dir = common.create_run_dir(tmp_path / "run", {"task": "walk", "seed": 0})
    assert json.loads((run_dir / "config.json").read_text()) == {"task": "walk", "seed": 0}
    common.append_metrics(run_dir, {"env_steps": 10, "loss": jnp.float32(0.5)})
    common.append_metrics(run_dir, {"env_steps": 20, "loss": np.float64(0.25)})
    assert common.read_metrics(run_dir) == [
        {"env_steps": 10, "loss": 0.5},
        {"env_steps": 20, "loss": 0.25},
    ]
    with pytest.raises(FileExistsError, match="already exists"):
        common.create_run_dir(run_dir, {})


def test_progress_line_reports_percent_steps_sps_eta_and_return():
    progress = common.Progress(total_steps=1000)
    progress.start_time -= 10.0  # pretend 10 s have passed
    line = progress.line(250, [{"eval_return_mean": 12.5, "eval_return_std": 1.5}])
    assert line.startswith("[ 25.0%]") and "250" in line and "ETA 0m30s" in line
    assert "25 SPS" in line and "12.50 ± 1.50 over episodes" in line  # one seed: its episodes
    seeds = [
        {"eval_return_mean": 10.0, "eval_return_std": 0.0},
        {"eval_return_mean": 14.0, "eval_return_std": 0.0},
    ]
    assert "12.00 ± 2.00 over 2 seeds" in progress.line(250, seeds)
    assert "ETA ? |" in common.Progress(total_steps=1000).line(0, seeds)  # no rate yet
    # several seeds: steps count per seed (as the header and the closing line); the rate and
    # the ETA are of all seeds' steps together
    three = common.Progress(total_steps=1000, num_seeds=3)
    three.start_time -= 10.0
    line = three.line(250, seeds + seeds[:1])
    assert line.startswith("[ 25.0%]") and "steps          250 per seed" in line
    assert "75 SPS over 3 seeds" in line and "ETA 0m30s" in line


def _fake_run(path, model, seed, offset):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"task": "walk", "model": model, "seed": seed}))
    for step in range(1, 6):
        common.append_metrics(
            path,
            {"seed": seed, "env_steps": step * 1_000_000, "eval_return_mean": offset + 10.0 * step},
        )


def test_plot_command_writes_a_png_from_two_fake_runs(tmp_path):
    _fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
    _fake_run(tmp_path / "b", "TruKAN-Fixed", 1, 5.0)
    _fake_run(tmp_path / "c", "KAN", 0, 2.0)
    out = tmp_path / "fig.png"
    result = subprocess.run(
        [
            sys.executable,
            str(analyze.__file__),
            "plot",
            str(tmp_path / "a"),
            str(tmp_path / "b"),
            str(tmp_path / "c"),
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    curves = analyze.cell_curves(analyze.load_runs([str(tmp_path / n) for n in "abc"]))
    steps, mean, low, high = common.aggregate(curves[("walk", "TruKAN-Fixed")])
    np.testing.assert_allclose(mean, 2.5 + 10.0 * np.arange(1, 6))
    np.testing.assert_allclose(high - low, 5.0)


def test_a_one_seed_curve_is_shaded_over_its_evaluation_episodes(tmp_path):
    _fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
    metrics = tmp_path / "a" / "metrics.jsonl"
    records = [
        {
            **r,
            "eval_return_min": r["eval_return_mean"] - 3,
            "eval_return_max": r["eval_return_mean"] + 4,
        }
        for r in common.read_metrics(tmp_path / "a")
    ]
    common.write_metrics(tmp_path / "a", records)
    config, records = common.run_records(tmp_path / "a")
    fig, ax = common.pyplot().subplots()
    common.draw_curve(ax, config["model"], common.seed_curves(records), records)
    shade = ax.collections[0].get_paths()[0].vertices  # fill_between's outline: (x, y) points
    steps = np.array([r["env_steps"] for r in records]) / 1e6
    assert set(np.round(shade[:, 0], 9)) == set(np.round(steps, 9))
    for x, r in zip(steps, records):
        at_x = shade[np.isclose(shade[:, 0], x), 1]
        np.testing.assert_allclose(
            [at_x.min(), at_x.max()], [r["eval_return_mean"] - 3, r["eval_return_mean"] + 4]
        )
    common.plot_learning_curve(tmp_path / "a", tmp_path / "one.png")
    assert (tmp_path / "one.png").stat().st_size > 10_000 and metrics.exists()


def test_a_runs_curve_says_whether_it_evaluated_the_mean_or_a_sampled_action(tmp_path, monkeypatch):
    labels, finish_axes = [], common.finish_axes
    monkeypatch.setattr(
        common,
        "finish_axes",
        lambda ax, title, ylabel: labels.append(ylabel) or finish_axes(ax, title, ylabel),
    )
    runs = {
        "rpo": {"algorithm": "rpo_trukan"},
        "brax": {"deterministic_eval": False},
        "brax-mean": {"deterministic_eval": True},
    }
    for name, extra in runs.items():  # an rpo file's config names it; brax_ppo.py's has its flag
        _fake_run(tmp_path / name, "TruKAN-Fixed" if name == "rpo" else "Brax-PPO", 0, 0.0)
        config = json.loads((tmp_path / name / "config.json").read_text())
        (tmp_path / name / "config.json").write_text(json.dumps({**config, **extra}))
        common.plot_learning_curve(tmp_path / name)
    assert labels == [
        f"eval episode return ({policy} action)" for policy in ("mean", "sampled", "mean")
    ]


def test_plot_command_fails_cleanly_on_a_missing_run(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(analyze.__file__),
            "plot",
            str(tmp_path / "x"),
            "-o",
            str(tmp_path / "f.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "error:" in result.stderr and "Traceback" not in result.stderr


def test_table_command_gives_last_and_peak_return_seeds_and_steps(tmp_path):
    _fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
    _fake_run(tmp_path / "b", "TruKAN-Fixed", 1, 5.0)
    (tmp_path / "b" / "metrics.jsonl").write_text(  # seed 1 fell back at its last eval
        (tmp_path / "b" / "metrics.jsonl")
        .read_text()
        .replace('"eval_return_mean": 55.0', '"eval_return_mean": 1.0')
    )
    _fake_run(tmp_path / "c", "KAN", 0, 2.0)
    result = subprocess.run(
        [sys.executable, str(analyze.__file__), "table", *(str(tmp_path / n) for n in "abc")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    rows = result.stdout.strip().splitlines()
    assert rows[0] == "#### HumanoidWalk"
    assert rows[4] == "| KAN | 52.0 | 52.0 | 1 | 5.00M |" + " not recorded |" * 3
    # seed 0 ends at its peak 50, seed 1 peaks at 45 and ends at 1
    assert rows[5] == (
        "| TruKAN-Fixed | 25.5 (1.0 - 50.0) | 47.5 (45.0 - 50.0) | 2 | 5.00M |"
        + " not recorded |" * 3
    )


def test_table_gives_training_steps_per_second_and_wall_time_of_both_record_kinds(tmp_path):
    rpo, brax = tmp_path / "rpo", tmp_path / "brax"
    for path, model in ((rpo, "MLP"), (brax, "Brax-PPO")):
        path.mkdir()
        (path / "config.json").write_text(json.dumps({"task": "FingerSpin", "model": model}))
    for steps, train_seconds in ((0, 0.0), (1000, 2.0), (2000, 4.0), (3000, 1.0)):
        for seed in (0, 1):  # two seeds in one program: 2000 env steps per interval
            common.append_metrics(
                rpo,
                {
                    "seed": seed,
                    "env_steps": steps,
                    "eval_return_mean": 1.0,
                    "train_seconds": train_seconds,
                    "wall_time": 60.0 + steps,
                },
            )
    for steps, sps in ((0, 0.0), (500, 90.0), (1000, 300.0), (1500, 310.0)):
        common.append_metrics(
            brax,
            {
                "seed": 0,
                "env_steps": steps,
                "eval_return_mean": 2.0,
                "sps": sps,
                "wall_time": 10.0 + steps / 10,
            },
        )
    rows = analyze.results_table([str(rpo), str(brax)]).splitlines()
    # rpo: 1000, 500 and 2000 steps/s, median 1000, ended at 3060 s; brax: median of 90, 300, 310
    assert rows[4] == "| Brax-PPO | 2.0 | 2.0 | 1 | 0.00M | 300 | 2m40s | not recorded |"
    assert rows[5] == (
        "| MLP | 1.0 (1.0 - 1.0) | 1.0 (1.0 - 1.0) | 2 | 0.00M | 1,000 | 51m00s | not recorded |"
    )


def test_table_by_setting_gives_a_row_per_model_and_setting_with_the_asked_columns(tmp_path):
    for setting, kl in (("tuned", 0.2), ("tuned+kl", 0.02)):
        run_dir = tmp_path / "study" / setting / "mlp-walk"
        run_dir.parent.mkdir(parents=True)
        _fake_run(run_dir, "MLP", 0, kl * 100)
        commit = {"tuned": "a" * 40, "tuned+kl": "b" * 40}[setting]
        (run_dir / "config.json").write_text(
            json.dumps(
                {"task": "walk", "model": "MLP", "provenance": {"commit": commit, "dirty": False}}
            )
        )
        records = common.read_metrics(run_dir)
        for i, record in enumerate(records[1:]):  # a logged KL, clip fraction and entropy
            record.update(approx_kl=kl * (i + 1), clip_fraction=0.1, entropy=float(i))
        common.write_metrics(run_dir, records)
    dirs = sorted(str(p) for p in (tmp_path / "study").glob("*/*"))
    rows = analyze.results_table(
        dirs, columns=("last", "kl", "clip", "entropy", "commit"), by_setting=True
    ).splitlines()
    assert rows[2] == (
        "| model, setting | last eval return | approx-KL (median) | "
        "clip fraction (median) | entropy at the end | commit |"
    )
    # KL over chunks 2-5 (step 1M has no training metrics here): 0.2 x (1..4), median 0.5
    assert rows[4] == "| MLP, tuned | 70.0 | 0.5 | 0.1 | 3.00 | aaaaaaa |"
    assert rows[5] == "| MLP, tuned+kl | 52.0 | 0.05 | 0.1 | 3.00 | bbbbbbb |"
    with pytest.raises(ValueError, match="unknown column.*bogus"):
        analyze.results_table(dirs, columns=("bogus",))


def test_table_names_the_card_and_marks_the_paper_cells_without_a_run(tmp_path):
    _fake_run(tmp_path / "a", "SineKAN", 0, 0.0)
    metrics = tmp_path / "a" / "metrics.jsonl"
    metrics.write_text(metrics.read_text().replace('"seed": 0', '"seed": 0, "device": "H9"'))
    text = analyze.results_table([str(tmp_path / "a")], paper_grid=True)
    tables = text.split("\n\n#### ")
    assert [t.splitlines()[0].strip("# ") for t in tables] == [
        "HumanoidStand",
        "HumanoidWalk",
        "HumanoidRun",
    ]
    rows = [r for r in text.splitlines() if r.startswith("| ") and r[2:5] not in ("mod", "---")]
    assert len(rows) == 16  # 3 tasks x (4 models + the MLP control) and Brax PPO on HumanoidWalk
    assert rows[0] == "| KAN |" + " not run yet |" * 7
    assert "| SineKAN | 50.0 | 50.0 | 1 | 5.00M | not recorded | not recorded | H9 |" in rows
    assert sum("not run yet" in row for row in rows) == 15


@pytest.mark.parametrize(
    "args, message",
    [
        (["table"], "table needs run directories (or --paper-grid)"),
        (["edges", "runs/x", "--top", "0"], "--top must be positive"),
        (["video", "runs/x", "--steps", "0"], "--steps, --width and --height must be positive"),
        (["plot", "runs/x", "--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_analysis_input_is_one_error_line_and_exit_2_as_in_training(args, message, capsys):
    try:
        code = analyze.main(args)
    except SystemExit as exit_info:  # argparse's own errors, as rpo_*.py's (OneLineParser)
        code = exit_info.code
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]


def test_common_imports_no_analysis_and_keeps_its_functions_short():
    # issue 31: common.py is the ground floor (analyze.py imports it, never the other way) and
    # reads top-down in short steps
    tree = ast.parse(Path(common.__file__).read_text())
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    }
    imported |= {
        node.module.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module
    }
    assert not imported & {
        "analyze",
        "brax_ppo",
        "bench",
        "rpo_trukan",
        "rpo_kan",
        "rpo_sinekan",
        "rpo_mlp",
    }, imported
    lengths = {
        node.name: node.end_lineno - node.lineno + 1
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef)
    }
    assert max(lengths.values()) <= 60, sorted(lengths.items(), key=lambda item: -item[1])[:3]


def test_an_rpo_file_and_common_copied_alone_train_and_draw_their_pictures(tmp_path, trukan_run):
    # trukan_run's flags: its programs are in the compilation cache when this runs after it
    root, cfg = Path(common.__file__).parent, trukan_run[0]
    for name in ("rpo_trukan.py", "common.py"):
        (tmp_path / name).write_bytes((root / name).read_bytes())
    changed = [
        f
        for f in dataclasses.fields(cfg)
        if getattr(cfg, f.name) != f.default and f.name != "run_dir"
    ]
    flags = [
        ("--" if getattr(cfg, f.name) else "--no-") + f.name.replace("_", "-")
        if f.type == "bool"
        else f"--{f.name.replace('_', '-')}={getattr(cfg, f.name)}"
        for f in changed
    ]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "rpo_trukan.py", *flags, "--run-dir=run"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    for picture in ("learning_curve.png", "edges.png"):
        assert (tmp_path / "run" / picture).stat().st_size > 10_000
    source = json.loads((tmp_path / "run" / "config.json").read_text())["provenance"]
    assert (source["commit"], source["dirty"]) == ("not a git checkout", None)
    assert source["argv"] == ["rpo_trukan.py", *flags, "--run-dir=run"]


def test_the_results_page_shows_the_table_of_the_committed_cpu_grid():
    root = Path(common.__file__).parent
    runs = sorted(str(p) for p in (root / "results" / "cpu").iterdir())
    assert len(runs) == 3 * (5 + 3)  # 3 tasks x (5 RPO models, Brax PPO's 3 one-seed runs)
    table = analyze.results_table(runs)
    assert table.count("| 3 | 0.31M |") == 3 * 6  # every cell: 3 seeds, the whole budget
    assert table in (root / "docs" / "results.md").read_text()


def test_every_committed_ablation_cell_ran_with_the_flags_ablation_sh_gives_it():
    # config.json's flags against the command scripts/ablation.sh prints for that cell now: a
    # preset or setting changed without its cells' book-keeping fails here (see tuning.md)
    root = Path(common.__file__).parent
    cells = sorted((root / "results" / "ablation").glob("*/*"))
    env = {
        **os.environ,
        "DRY_RUN": "1",
        "MODELS": "mlp trukan-fixed trukan-learnable kan sinekan",
        "TASKS": "PointMass CartpoleSwingup WalkerWalk",
    }
    settings = sorted({cell.parent.name for cell in cells})
    printed = subprocess.run(
        ["bash", "scripts/ablation.sh", *settings],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    commands = {
        line.split(" --run-dir ")[1]: line.split(" --run-dir ")[0].split()
        for line in printed.splitlines()
    }
    modules = {m.__name__ + ".py": m for m in (rpo_kan, rpo_mlp, rpo_sinekan, rpo_trukan)}
    for cell in cells:
        script, *argv = commands[str(cell.relative_to(root))]
        _assert_ran_with(cell, modules[script], argv)
    assert len(cells) > 80


def _assert_ran_with(cell, module, argv):
    """cell's config.json holds the flags that argv gives module. A flag newer than the run is
    missing from it and counts at its default, which keeps the behaviour from before the flag."""
    cfg = common.parse_args(module.Config, argv, "", module.PRESETS)[0].resolved()
    saved = json.loads((cell / "config.json").read_text())
    if module is rpo_trukan and "norm" not in saved:  # --norm replaced two booleans
        saved["norm"] = (
            "none"
            if not saved["layer_norm"]
            else "layernorm"
            if saved.get("input_layer_norm", True)
            else "layernorm-hidden"
        )
    for field in dataclasses.fields(cfg):
        if field.name not in common.DERIVED_KEYS | {"run_dir"}:
            assert saved.get(field.name, field.default) == getattr(cfg, field.name), (
                str(cell),
                field.name,
            )


def test_every_committed_cpu_grid_cell_ran_at_its_presets_flags():
    root = Path(common.__file__).parent
    size = [
        "--perturb",
        "update",
        "--num-seeds",
        "3",
        "--num-envs",
        "64",
        "--num-eval-envs",
        "16",
        "--total-steps",
        "307200",
        "--eval-every",
        "61440",
    ]  # the Makefile's CPU_RPO
    models = {
        "trukan-learnable": (rpo_trukan, ["--learnable-knots"]),
        "trukan-fixed": (rpo_trukan, []),
        "kan": (rpo_kan, []),
        "sinekan": (rpo_sinekan, []),
        "mlp": (rpo_mlp, []),
    }
    cells = 0
    for grid, preset in (
        ("cpu", "paper"),
        ("cpu-brax", "brax"),
        ("cpu-tuned", "tuned"),
        ("cpu-tuned-j2", "tuned"),
    ):
        for cell in sorted((root / "results" / grid).glob("[!b]*")):  # not brax_ppo-*
            model = next(name for name in models if cell.name.startswith(name + "-"))
            module, flags = models[model]
            task = cell.name[len(model) + 1 :]
            _assert_ran_with(cell, module, ["--task", task, "--preset", preset, *size, *flags])
            cells += 1
    assert cells == 5 * 3 + 3 + 12 + 12  # the paper grid, the MLP at brax, the KANs at tuned twice


def test_the_tuned_grid_trained_two_cells_at_a_time_has_the_same_numbers_but_its_timings():
    """CPU_JOBS=2 (results/cpu-tuned-j2) changes how long the cells take, not what they compute."""
    root = Path(common.__file__).parent / "results"
    timings = {"wall_time", "sps", "compile_seconds", "train_seconds", "eval_seconds"}
    cells = sorted(p.name for p in (root / "cpu-tuned").iterdir())
    assert cells == sorted(p.name for p in (root / "cpu-tuned-j2").iterdir())
    for cell in cells:
        one, two = (
            common.read_metrics(root / grid / cell) for grid in ("cpu-tuned", "cpu-tuned-j2")
        )
        assert len(one) == len(two) == 18, cell  # 6 evaluations x 3 seeds
        for a, b in zip(one, two):
            assert {k: v for k, v in a.items() if k not in timings} == {
                k: v for k, v in b.items() if k not in timings
            }, (cell, a["env_steps"])


# A stand-in for .venv/bin/python in the grid driver below: it logs its argv, "trains" by
# writing a finished metrics.jsonl into its run dir, and fails for fail.py until $MENDED is set.
FAKE_PYTHON = """#!/usr/bin/env bash
echo "$*" >> "$CALLS"
[ "$1" = analyze.py ] && exit 0
dir=; prev=
for arg in "$@"; do case $prev in --run-dir|--resume) dir=$arg;; esac; prev=$arg; done
echo "training $1"
if [ "$1" = fail.py ] && [ -z "${MENDED:-}" ]; then echo "diverged" >&2; exit 3; fi
mkdir -p "$dir" && echo '{"env_steps": 307200, "seed": 0}' > "$dir/metrics.jsonl"
"""


def test_the_cpu_grid_trains_each_cell_once_two_at_a_time_and_a_failed_cell_fails_it(tmp_path):
    """make reproduce-cpu CPU_JOBS=2 with a fake python: every cell runs (the failed one does not
    stop the others), the grid exits non-zero before its figure, each line carries its cell's
    name, a rerun trains only what is unfinished (resuming a cell with a checkpoint)."""
    root = Path(common.__file__).parent
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python").write_text(FAKE_PYTHON)
    (tmp_path / "bin" / "python").chmod(0o755)
    (tmp_path / "res" / "part-PointMass").mkdir(parents=True)
    (tmp_path / "res" / "part-PointMass" / "checkpoint.npz").write_bytes(b"")
    make = [
        "make",
        "-s",
        "reproduce-cpu",
        f"BIN={tmp_path / 'bin'}",
        "CPU_JOBS=2",
        "CPU_TASKS=PointMass",
        f"CPU_RESULTS={tmp_path / 'res'}",
        f"BRAX_RESULTS={tmp_path / 'brax'}",
        f"CPU_FIGURE={tmp_path / 'grid.png'}",
        'CPU_MODELS="ok ok.py --flag" "bad fail.py" "part part.py"',
    ]
    env = {**os.environ, "CALLS": str(tmp_path / "calls")}
    first = subprocess.run(make, cwd=root, env=env, capture_output=True, text=True)
    assert first.returncode != 0
    calls = (tmp_path / "calls").read_text().splitlines()
    assert len(calls) == 6 and not any(c.startswith("analyze.py") for c in calls)  # no figure
    assert sum(c.startswith("brax_ppo.py --task PointMass --seed") for c in calls) == 3
    assert any(
        c.startswith("ok.py --flag --task PointMass --preset paper --perturb update") for c in calls
    )
    assert f"part.py --resume {tmp_path / 'res' / 'part-PointMass'}" in calls
    assert "bad-PointMass: diverged" in first.stdout + first.stderr
    assert "ok-PointMass: training ok.py" in first.stdout
    for cell in ("ok-PointMass", "part-PointMass"):  # trained although bad-PointMass failed
        assert common.read_metrics(tmp_path / "res" / cell)[0]["env_steps"] == 307200
    second = subprocess.run(
        make, cwd=root, env={**env, "MENDED": "1"}, capture_output=True, text=True
    )
    assert second.returncode == 0, second.stderr
    calls = (tmp_path / "calls").read_text().splitlines()[6:]
    assert [c.split()[:2] for c in calls] == [
        ["fail.py", "--task"],
        ["analyze.py", "plot"],
        ["analyze.py", "table"],
    ]


def test_the_tuning_page_shows_the_tables_of_the_committed_parity_and_ablation_runs(capsys):
    root = Path(common.__file__).parent
    sys.path.insert(0, str(root / "scripts"))
    import ablation_table

    page = (root / "docs" / "tuning.md").read_text()
    assert ablation_table.main() == 0
    assert capsys.readouterr().out.strip() in page
    parity = analyze.results_table(
        [str(p) for p in sorted((root / "results" / "cpu-brax").iterdir())]
    )
    for row in parity.splitlines():
        if row.startswith("| MLP |"):  # MLP-RPO --preset brax: last return and its seeds' range
            assert row.split(" | ")[1] in page, row
    tuned = sorted(str(p) for p in (root / "results" / "cpu-tuned").iterdir())
    assert analyze.results_table(tuned) in page  # the tuned grid's table, as analyze.py prints it
    mean_action = sorted(str(p) for p in (root / "results" / "brax-deterministic").iterdir())
    assert analyze.results_table(mean_action) in page  # Brax PPO evaluated by its mean action
    brax_advantage = sorted(str(p) for p in (root / "results" / "brax-advantage").glob("mlp-*"))
    assert analyze.results_table(brax_advantage) in page  # the MLP with Brax's advantages
    for cell in ("mlp-PointMass", "mlp-PointMass-squash"):  # Brax's init, then its policy too
        assert analyze.results_table([str(root / "results" / "brax-init" / cell)]) in page
    for cell in ("mlp-PointMass", "mlp-PointMass-batch"):  # every difference at once
        assert analyze.results_table([str(root / "results" / "brax-all" / cell)]) in page
    for task in ("PointMass", "CartpoleSwingup", "WalkerWalk"):  # Brax PPO's network widths
        widths = sorted(str(p) for p in (root / "results" / "brax-widths").glob(f"mlp-{task}-s*"))
        assert analyze.results_table(widths) in page
    import seeds_table

    assert seeds_table.table() in page  # PointMass over six seeds
    long = sorted(str(p) for p in (root / "results" / "pointmass-long").iterdir())
    assert analyze.results_table(long) in page  # SineKAN's PointMass at three times the steps
