"""common.py: env wrapper, normalisers, evaluator, run directory, checkpoints, provenance,
the learning curve a run draws, the committed grids' flags."""

import ast
import dataclasses
import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import common
import rpo_kan
import rpo_mlp
import rpo_sinekan
import rpo_trukan
from conftest import fake_run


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
    # the fourth finisher takes entry 0 again
    for (_, o), slot in zip(starts, [0, 1, 2, 0], strict=True):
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


def test_a_one_seed_curve_is_shaded_over_its_evaluation_episodes(tmp_path):
    fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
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
    for x, r in zip(steps, records, strict=True):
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
        fake_run(tmp_path / name, "TruKAN-Fixed" if name == "rpo" else "Brax-PPO", 0, 0.0)
        config = json.loads((tmp_path / name / "config.json").read_text())
        (tmp_path / name / "config.json").write_text(json.dumps({**config, **extra}))
        common.plot_learning_curve(tmp_path / name)
    assert labels == [
        f"eval episode return ({policy} action)" for policy in ("mean", "sampled", "mean")
    ]


def test_a_legend_too_long_for_its_panel_goes_below_the_axes():
    plt = common.pyplot()
    for curves in (common.LEGEND_INSIDE_MAX, common.LEGEND_INSIDE_MAX + 1):
        fig, ax = plt.subplots()
        for i in range(curves):
            ax.plot([0, 1], [i, i], label=f"curve {i}")
        common.finish_axes(ax, "title", "return")
        fig.canvas.draw()
        legend_top = ax.get_legend().get_window_extent().y1
        axes_bottom = ax.get_window_extent().y0
        assert (legend_top < axes_bottom) == (curves > common.LEGEND_INSIDE_MAX)
        plt.close(fig)


def test_common_imports_no_analysis_or_algorithm_file():
    # common.py is the ground floor: analyze.py and the rpo files import it, never the other way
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
    algorithms = {"analyze", "brax_ppo", "bench", "rpo_trukan", "rpo_kan", "rpo_sinekan", "rpo_mlp"}
    assert not imported & algorithms, imported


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


def load_study_script():
    """scripts/study.py as a module (scripts/ is no package)."""
    path = Path(common.__file__).parent / "scripts" / "study.py"
    spec = importlib.util.spec_from_file_location("study", path)
    study = importlib.util.module_from_spec(spec)
    sys.modules["study"] = study  # its NamedTuples look their module up
    spec.loader.exec_module(study)
    return study


def test_every_committed_study_cell_ran_with_the_flags_study_py_gives_it():
    # config.json's flags against the command scripts/study.py gives that cell now: a preset or
    # a setting changed without its cells being rerun fails here, and so does a cell no
    # setting names (results/ holds what the docs use)
    study = load_study_script()
    root = Path(common.__file__).parent
    modules = {m.__name__ + ".py": m for m in (rpo_kan, rpo_mlp, rpo_sinekan, rpo_trukan)}
    cells = 0
    for name, spec in study.STUDIES.items():
        for setting_dir in sorted((root / "results" / name).glob("*")):
            assert setting_dir.name in spec.settings, f"{setting_dir} is no setting of {name}"
            _, models, tasks = study.setting_cells(spec, setting_dir.name)
            for cell in sorted(setting_dir.iterdir()):
                model = next(m for m in models if cell.name.startswith(m + "-"))
                task, _, seed = cell.name[len(model) + 1 :].partition("-s")
                assert task in tasks, cell
                _, command = study.cell_command(
                    root / "results", name, setting_dir.name, model, task, int(seed or 0)
                )
                script, *argv = command[1:-2]  # no interpreter, no --run-dir
                _assert_ran_with(cell, modules[script], argv)
                cells += 1
    assert cells >= 43  # the ablation's cells at least


def test_a_study_cell_with_evaluations_and_no_checkpoint_is_kept_and_refused(tmp_path, capsys):
    # a fresh clone's unfinished cells hold committed metrics but no checkpoint: the study
    # must not wipe them to start over; a start that died before any evaluation is cleared
    study = load_study_script()
    marker = tmp_path / "trained"
    command = [sys.executable, "-c", f"open({str(marker)!r}, 'w')"]
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "config.json").write_text(json.dumps({"total_steps": 10}))
    (kept / "metrics.jsonl").write_text(json.dumps({"env_steps": 0}) + "\n")
    assert study.train_cell(kept, command) == 2
    assert "holds evaluations but no checkpoint" in capsys.readouterr().err
    assert sorted(p.name for p in kept.iterdir()) == ["config.json", "metrics.jsonl"]
    assert not marker.exists()
    died = tmp_path / "died"
    died.mkdir()
    (died / "config.json").write_text(json.dumps({"total_steps": 10}))
    assert study.train_cell(died, command) == 0
    assert marker.exists() and not any(died.iterdir())


def test_a_sigterm_to_the_study_stops_its_running_cells_and_starts_no_other(tmp_path, capsys):
    # the study passes SIGTERM on to a cell's trainer, which stops itself (exit 143) while the
    # study still prints its lines; a cell after it is not started
    study = load_study_script()
    cells = study.RunningCells()
    ready = tmp_path / "ready"
    trainer = (
        "import signal, sys, time\n"
        "def stop(*_):\n"
        "    print('stopping after its chunk', flush=True)\n"
        "    sys.exit(143)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        f"open({str(ready)!r}, 'w')\n"
        "time.sleep(120)\n"
    )
    codes = []
    cell = threading.Thread(
        target=lambda: codes.append(
            study.train_cell(tmp_path / "running", [sys.executable, "-c", trainer], cells)
        )
    )
    cell.start()
    deadline = time.time() + 60
    while not ready.exists() and time.time() < deadline:
        time.sleep(0.05)
    cells.stop(signal.SIGTERM, None)
    cell.join(timeout=60)
    assert codes == [143]
    assert "running: stopping after its chunk" in capsys.readouterr().out
    marker = tmp_path / "trained"
    later = [sys.executable, "-c", f"open({str(marker)!r}, 'w')"]
    assert study.train_cell(tmp_path / "later", later, cells) == 143
    assert not marker.exists() and not cells.processes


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
    # --eval-batch changes when the evaluations run, not what they measure (tested)
    for field in dataclasses.fields(cfg):
        if field.name not in common.DERIVED_KEYS | {"run_dir", "eval_batch"}:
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
    for grid, preset in (("cpu-paper", "paper"), ("cpu-brax", "brax"), ("cpu-tuned", "tuned")):
        for cell in sorted((root / "results" / grid).iterdir()):
            model = next(name for name in models if cell.name.startswith(name + "-"))
            module, flags = models[model]
            task = cell.name[len(model) + 1 :]
            _assert_ran_with(cell, module, ["--task", task, "--preset", preset, *size, *flags])
            cells += 1
    # the paper grid, the MLP at brax, three KANs at tuned (TruKAN-Fixed's and the MLP's tuned
    # cells are the trust-region study's, on today's code)
    assert cells >= 5 * 3 + 3 + 9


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


def test_obs_stats_merge_matches_numpy_mean_and_variance():
    rng = np.random.default_rng(9)
    chunks = [rng.normal(3.0, 2.0, (n, 4)).astype(np.float32) for n in (5, 17, 40)]
    stats = common.init_obs_stats(4)
    for chunk in chunks:
        stats = common.update_obs_stats(stats, jnp.asarray(chunk))
    everything = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, everything.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2 / stats.count, everything.var(0), rtol=1e-4)
    normalized = common.normalize_obs(stats, jnp.asarray(everything))
    np.testing.assert_allclose(normalized.mean(0), 0.0, atol=1e-4)


def numpy_normalize_rewards(rollouts, dones, gamma):
    """CleanRL's NormalizeReward, per env: the discounted return G = gamma G + r restarts
    after an episode's last step; rewards are divided by the std of every G seen so far
    (here the statistics take a whole rollout at a time)."""
    running = np.zeros(rollouts[0].shape[1])
    seen, scaled = [], []
    for rewards, done in zip(rollouts, dones, strict=True):
        for t in range(len(rewards)):
            running = gamma * running + rewards[t]
            seen.append(running.copy())
            running = np.where(done[t], 0.0, running)
        scaled.append(rewards / np.sqrt(np.var(np.concatenate(seen)) + 1e-8))
    return scaled, running


def test_scale_rewards_matches_a_numpy_loop_over_episodes_ending_mid_rollout():
    rng = np.random.default_rng(11)
    rollouts = [rng.uniform(0, 1, (6, 4)).astype(np.float32) for _ in range(3)]
    dones = [rng.random((6, 4)) < 0.25 for _ in range(3)]
    assert any(d[1:-1].any() for d in dones)
    stats, discounted, ours = common.init_obs_stats(1), jnp.zeros(4), []
    for rewards, done in zip(rollouts, dones, strict=True):
        stats, discounted, scaled = common.scale_rewards(
            stats, discounted, jnp.asarray(rewards), jnp.asarray(done), 0.97
        )
        ours.append(scaled)
    expected, running = numpy_normalize_rewards(rollouts, dones, 0.97)
    for a, b in zip(ours, expected, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4)
    np.testing.assert_allclose(discounted, running, rtol=1e-5)
