"""Resume after SIGKILL, the stop on SIGTERM, the NaN guard, and bad input: one clear line,
exit code 2 (seeds, sharding and several hosts are test_sharding.py)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax.numpy as jnp
import pytest

import common
import rpo_kan
import rpo_trukan as R
from conftest import SMALL, free_port, fresh_runners

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """An uninterrupted small run: its directory and final runner state."""
    run_dir = tmp_path_factory.mktemp("runs") / "full"
    assert R.main(SMALL + ["--run-dir", str(run_dir)]) == 0
    like = fresh_runners(R, common.parse_args(R.Config, SMALL)[0])
    return run_dir, R.RunnerState(*common_load(run_dir, like))


def common_load(run_dir, like):
    return common.load_checkpoint(run_dir / "checkpoint.npz", like)[0]


def test_a_run_killed_with_sigkill_and_resumed_ends_with_the_same_parameters(
    finished_run, tmp_path
):
    full_dir, full = finished_run
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "rpo_trukan.py"), *SMALL, "--run-dir", str(run_dir)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    metrics = run_dir / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    assert proc.wait() == -signal.SIGKILL, "the run must be killed mid-way for this test"
    done_before = len(metrics.read_text().splitlines())
    assert done_before < 9  # the step-0 eval and 8 chunks

    assert R.main(["--resume", str(run_dir)]) == 0
    resumed = common_load(run_dir, full)
    chex.assert_trees_all_close(resumed.params, full.params, rtol=1e-5, atol=1e-6)
    records = [json.loads(line) for line in metrics.read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [4096 * i for i in range(9)]
    full_records = [
        json.loads(line) for line in (full_dir / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["eval_return_mean"] for r in records] == pytest.approx(
        [r["eval_return_mean"] for r in full_records], rel=1e-4
    )


def test_a_nan_stops_the_run_naming_the_step_and_keeps_the_last_checkpoint(
    finished_run, tmp_path, capsys
):
    run_dir = tmp_path / "nan"
    shutil.copytree(finished_run[0], run_dir)
    # A finite but huge critic bias: the values' squares overflow inside the next chunk. Data,
    # not a patched function, so the program compiled for finished_run is reused.
    path = run_dir / "checkpoint.npz"
    runner, meta = common.load_checkpoint(path, finished_run[1])
    critic = {**runner.params["critic"]}
    critic["layer2"] = {**critic["layer2"], "bias": jnp.full_like(critic["layer2"]["bias"], 1e30)}
    common.save_checkpoint(path, runner._replace(params={**runner.params, "critic": critic}), meta)
    before = path.read_bytes(), (run_dir / "metrics.jsonl").read_text()
    code = R.main(["--resume", str(run_dir), "--total-steps", str(10 * 4096)])
    err = capsys.readouterr().err
    assert code == 2
    assert "non-finite" in err and "value_loss" in err and "env step 36,864" in err
    assert (run_dir / "checkpoint.npz").read_bytes() == before[0]
    assert (run_dir / "metrics.jsonl").read_text() == before[1]


def _error_line(capsys):
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    return lines[0]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "humanoid"], "unknown task 'humanoid'"),
        (["--num-envs", "0"], "--num-envs must be positive"),
        (["--total-steps", "-5"], "--total-steps must be positive"),
        (["--num-envs", "3", "--unroll-length", "5"], "not divisible into 32 minibatches"),
        (["--num-minibatches", "64", "--accumulate", "24"], "not a multiple of --accumulate 24"),
        (["--num-knots", "0"], "--order and --num-knots must be >= 1"),
        (["--target-kl", "-0.1"], "--target-kl must be >= 0 (0: off)"),
        (["--min-std", "0"], "need 0 < --min-std < --max-std"),
        (["--head-scale", "0"], "--head-scale must be positive"),
        (["--eval-batch", "0"], "--eval-batch must be positive"),
    ],
)
def test_bad_sizes_and_names_give_one_line_and_exit_2(args, message, capsys, tmp_path):
    assert R.main(args + ["--run-dir", str(tmp_path / "never")]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize(
    "args, full",
    [
        (["--total-step", "10"], "--total-steps"),
        (["--learning-r=0.5"], "--learning-rate"),
        (["--no-clip-val"], "--no-clip-value"),
    ],
)
def test_an_abbreviated_flag_is_refused_naming_the_full_one(args, full, capsys):
    with pytest.raises(SystemExit) as exit_info:
        R.main(args)
    assert exit_info.value.code == 2
    line = _error_line(capsys)
    assert "abbreviations are refused" in line and full in line


def test_the_given_flags_are_what_was_parsed_in_any_spelling():
    argv = ["--resume", "x", "--total-steps=500", "--no-clip-value", "--preset", "tuned"]
    cfg, given, resume, _ = common.parse_args(R.Config, argv, "", R.PRESETS)
    assert given == {"total_steps": 500, "clip_value": False, "preset": "tuned"} and resume == "x"
    assert cfg.gamma == R.PRESETS["tuned"]["gamma"] and "gamma" not in given  # the preset's


def test_resume_with_more_total_steps_extends_the_run_and_records_the_resume(
    finished_run, tmp_path
):
    run_dir = tmp_path / "extended"
    shutil.copytree(finished_run[0], run_dir)
    assert R.main(["--resume", str(run_dir), "--total-steps", str(9 * 4096)]) == 0
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [4096 * i for i in range(10)]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["total_steps"] == 8 * 4096  # the flags the run started with
    assert [resume["argv"] for resume in config["resumed"]] == [sys.argv]
    assert config["resumed"][0]["commit"] == config["provenance"]["commit"]


def test_evaluations_run_in_batches_record_what_each_records_alone(finished_run, tmp_path, capsys):
    """--eval-batch 4: the 9 evaluations in batches of 4, 4 and 1 (the last padded), each
    recorded as after its own chunk; the run trains as without it, may be resumed with another
    batch, and checkpoints after each batch."""
    full_dir, full = finished_run
    run_dir = tmp_path / "batched"
    assert R.main(SMALL + ["--eval-batch", "4", "--run-dir", str(run_dir)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("| evaluated with its batch") == 9  # every chunk's line, and step 0's
    assert [
        line.split(":")[0].split()[-1] for line in printed.splitlines() if "after step" in line
    ] == [f"{4096 * i:,}" for i in range(9)]
    batched, alone = common.read_metrics(run_dir), common.read_metrics(full_dir)
    assert [r["env_steps"] for r in batched] == [r["env_steps"] for r in alone]
    for a, b in zip(batched, alone, strict=True):
        for key in ("eval_return_mean", "eval_return_std", "eval_length_mean", "policy_loss"):
            if key in b:  # the step-0 record holds the evaluation alone
                assert a[key] == pytest.approx(b[key], rel=1e-4, abs=1e-6), key
    chex.assert_trees_all_close(common_load(run_dir, full).params, full.params, rtol=1e-5)

    assert (
        R.main(["--resume", str(run_dir), "--total-steps", str(9 * 4096), "--eval-batch", "1"]) == 0
    )
    assert [r["env_steps"] for r in common.read_metrics(run_dir)] == [4096 * i for i in range(10)]


def test_a_sigterm_stops_the_run_after_its_chunk_with_the_waiting_evaluations_kept(
    finished_run, tmp_path
):
    """--eval-batch 4 and SIGTERM after chunk 2: the run evaluates what waits for its batch,
    checkpoints there and exits 143, instead of dying with chunks 1-2 unevaluated and unsaved;
    resumed, it ends as the uninterrupted run. (After the test above: its programs come from
    the persistent cache.)"""
    full_dir, full = finished_run
    run_dir = tmp_path / "terminated"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "rpo_trukan.py"), *SMALL, "--eval-batch", "4"]
        + ["--run-dir", str(run_dir)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in proc.stdout:  # chunk 2's progress line: its evaluation waits for its batch
        if f"steps {8192:>12,} |" in line:
            os.kill(proc.pid, signal.SIGTERM)
            break
    proc.stdout.read()
    assert proc.wait(timeout=300) == 143
    stopped = proc.stderr.read().strip().splitlines()[-1]
    assert stopped.startswith("stopped: SIGTERM: stopped after chunk ") and str(run_dir) in stopped
    chunks_done = int(stopped.split("after chunk ")[1].split()[0])
    assert 2 <= chunks_done < 8
    records = common.read_metrics(run_dir)
    assert [r["env_steps"] for r in records] == [4096 * i for i in range(chunks_done + 1)]
    _, meta = common.load_checkpoint(run_dir / "checkpoint.npz", full)
    assert meta["env_steps"] == 4096 * chunks_done

    assert R.main(["--resume", str(run_dir)]) == 0
    chex.assert_trees_all_close(common_load(run_dir, full).params, full.params, rtol=1e-5)
    resumed, alone = common.read_metrics(run_dir), common.read_metrics(full_dir)
    assert [r["env_steps"] for r in resumed] == [r["env_steps"] for r in alone]
    assert [r["eval_return_mean"] for r in resumed] == pytest.approx(
        [r["eval_return_mean"] for r in alone], rel=1e-4
    )


def test_unknown_flag_and_bad_choice_exit_2_with_one_line(capsys):
    for args in (["--bogus", "1"], ["--perturb", "sideways"]):
        with pytest.raises(SystemExit) as exit_info:
            R.main(args)
        assert exit_info.value.code == 2
        _error_line(capsys)


def test_an_existing_run_dir_is_refused_and_left_untouched(finished_run, capsys):
    run_dir = finished_run[0]
    before = (run_dir / "metrics.jsonl").read_text()
    assert R.main(SMALL + ["--run-dir", str(run_dir)]) == 2
    line = _error_line(capsys)
    assert "already exists" in line and "--resume" in line
    assert (run_dir / "metrics.jsonl").read_text() == before


def test_resume_of_a_missing_or_corrupt_checkpoint_fails_cleanly(finished_run, tmp_path, capsys):
    assert R.main(["--resume", str(tmp_path / "missing")]) == 2
    assert "does not exist" in _error_line(capsys)
    run_dir = tmp_path / "corrupt"
    shutil.copytree(finished_run[0], run_dir)
    data = (run_dir / "checkpoint.npz").read_bytes()
    (run_dir / "checkpoint.npz").write_bytes(data[: len(data) // 3])
    assert R.main(["--resume", str(run_dir)]) == 2
    assert "truncated or corrupt" in _error_line(capsys)


def test_resume_with_another_model_or_config_is_refused(finished_run, capsys):
    run_dir = str(finished_run[0])
    assert rpo_kan.main(["--resume", run_dir]) == 2
    assert "written by another model (TruKAN-Fixed)" in _error_line(capsys)
    assert R.main(["--resume", run_dir, "--learning-rate", "0.5"]) == 2
    assert "--learning-rate 0.5 differs" in _error_line(capsys)
    assert R.main(["--resume", run_dir, "--learnable-knots"]) == 2
    assert "--learnable-knots True differs" in _error_line(capsys)


def test_the_cli_prints_no_traceback_on_bad_input():
    result = subprocess.run(
        [sys.executable, str(ROOT / "rpo_trukan.py"), "--num-envs", "-1"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert result.returncode == 2
    assert (
        "Traceback" not in result.stderr and "error: --num-envs must be positive" in result.stderr
    )


def test_distributed_without_a_run_dir_is_refused(capsys):
    assert R.main(SMALL + ["--distributed"]) == 2
    assert "--distributed needs --run-dir" in _error_line(capsys)


def test_distributed_into_an_existing_run_dir_is_refused_by_every_process(finished_run):
    """Process 1 alone, its coordinator never started: it must refuse the existing run dir
    itself (exit 2) instead of waiting for process 0, which is the one that would notice."""
    run_dir, _ = finished_run
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COORDINATOR_ADDRESS": f"localhost:{free_port()}",
        "JAX_NUM_PROCESSES": "2",
        "JAX_PROCESS_ID": "1",
    }
    host = subprocess.run(
        [
            sys.executable,
            str(ROOT / "rpo_trukan.py"),
            *SMALL,
            "--distributed",
            "--run-dir",
            str(run_dir),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert host.returncode == 2
    assert "already exists" in host.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("before", [print, None])
def test_the_sigterm_stop_gives_back_the_handler_it_replaced(monkeypatch, before):
    """Python's handler, or the default where the one before was installed outside Python
    (signal.signal then returns None): after a run SIGTERM is no longer the stop's."""
    installed = []
    monkeypatch.setattr(
        common.signal, "signal", lambda signum, handler: installed.append(handler) or before
    )
    with common.StopOnSigterm() as stop:
        assert installed == [stop.request]
    assert installed == [stop.request, signal.SIG_DFL if before is None else before]
