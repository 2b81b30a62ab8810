"""Resume after SIGKILL, the NaN guard, and bad input: one clear line, exit code 2."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import pytest

import common
import rpo_kan
import rpo_trukan as R

ROOT = Path(__file__).resolve().parents[1]
# Small CartpoleSwingup runs: 8 chunks of 4 iterations of 64 envs x 16 steps.
SMALL = ["--task", "CartpoleSwingup", "--num-envs", "64", "--unroll-length", "16",
         "--num-minibatches", "4", "--accumulate", "2", "--update-epochs", "1", "--hidden", "4",
         "--num-eval-envs", "2", "--episode-length", "50", "--eval-every", "4096",
         "--total-steps", str(8 * 4096)]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """An uninterrupted small run: its directory and final runner state."""
    run_dir = tmp_path_factory.mktemp("runs") / "full"
    assert R.main(SMALL + ["--run-dir", str(run_dir)]) == 0
    like = common.init_runners(R.make_train(common.parse_args(R.Config, SMALL)[0]))
    return run_dir, R.RunnerState(*common_load(run_dir, like))


def common_load(run_dir, like):
    return common.load_checkpoint(run_dir / "checkpoint.npz", like)[0]


def test_a_run_killed_with_sigkill_and_resumed_ends_with_the_same_parameters(finished_run,
                                                                            tmp_path):
    full_dir, full = finished_run
    run_dir = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(ROOT / "rpo_trukan.py"), *SMALL,
                             "--run-dir", str(run_dir)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
    full_records = [json.loads(line) for line in (full_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["eval_return_mean"] for r in records] == pytest.approx(
        [r["eval_return_mean"] for r in full_records], rel=1e-4)


def test_a_nan_stops_the_run_naming_the_step_and_keeps_the_last_checkpoint(
        finished_run, tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "nan"
    shutil.copytree(finished_run[0], run_dir)
    before = (run_dir / "checkpoint.npz").read_bytes(), (run_dir / "metrics.jsonl").read_text()
    monkeypatch.setattr(R, "clipped_value_loss", lambda *args: jnp.float32(jnp.nan))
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


@pytest.mark.parametrize("args, message", [
    (["--task", "humanoid"], "unknown task 'humanoid'"),
    (["--num-envs", "0"], "--num-envs must be positive"),
    (["--total-steps", "-5"], "--total-steps must be positive"),
    (["--num-envs", "3", "--unroll-length", "5"], "not divisible into 32 minibatches"),
    (["--num-minibatches", "64", "--accumulate", "24"], "not a multiple of --accumulate 24"),
    (["--num-knots", "0"], "--order and --num-knots must be >= 1"),
])
def test_bad_sizes_and_names_give_one_line_and_exit_2(args, message, capsys, tmp_path):
    assert R.main(args + ["--run-dir", str(tmp_path / "never")]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "never").exists()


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
    result = subprocess.run([sys.executable, str(ROOT / "rpo_trukan.py"), "--num-envs", "-1"],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "error: --num-envs must be positive" in result.stderr


TWO_CHUNKS = [a if a != str(8 * 4096) else str(2 * 4096) for a in SMALL]


def _records(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def _same(records_a, records_b, keys=("eval_return_mean", "policy_loss", "value_loss", "entropy"),
          atol=1e-6, rtol=1e-4):
    for a, b in zip(records_a, records_b, strict=True):
        assert (a["seed"], a["env_steps"]) == (b["seed"], b["env_steps"])
        for key in keys:
            if key in a or key in b:  # the step-0 record holds the evaluation alone
                assert a[key] == pytest.approx(b[key], rel=rtol, abs=atol), key


@pytest.fixture(scope="module")
def three_seeds(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("seeds") / "three"
    assert R.main(TWO_CHUNKS + ["--num-seeds", "3", "--run-dir", str(run_dir)]) == 0
    return run_dir


def test_each_seed_of_a_multi_seed_run_equals_its_single_seed_run(three_seeds, tmp_path):
    records = _records(three_seeds)
    assert [(r["seed"], r["env_steps"]) for r in records] == [
        (s, step) for step in (0, 4096, 8192) for s in (0, 1, 2)]
    assert R.main(TWO_CHUNKS + ["--seed", "1", "--run-dir", str(tmp_path / "one")]) == 0
    # vmap's batched matmuls sum in another order than the single-seed program's, and RL
    # feedback grows the difference (measured at b8a74f5: 4e-4 relative on an eval return of
    # 0.0035 after two chunks, 2e-5 on the value loss); a seed mix-up is a different run.
    _same([r for r in records if r["seed"] == 1], _records(tmp_path / "one"), rtol=2e-3)
    assert records[0]["eval_return_mean"] != records[1]["eval_return_mean"], "seeds must differ"


def _start_trukan(args, env):
    """rpo_trukan.py in a process of its own, its output piped (read it with communicate)."""
    return subprocess.Popen([sys.executable, str(ROOT / "rpo_trukan.py"), *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _start_on_four_cpu_devices(args, run_dir):
    return _start_trukan(args + ["--run-dir", str(run_dir)],
                         {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
                          "JAX_PLATFORMS": "cpu"})


def _finished_on_four_devices(process):
    stdout, stderr = process.communicate(timeout=900)
    assert process.returncode == 0, stderr[-2000:]
    assert "on 4 device(s)" in stdout


def _first_chunk(records):
    # Sharded programs sum in another order; RL feedback grows those float differences
    # (measured: < 1e-4 after one chunk, up to 3e-2 on a near-zero loss after two), so the
    # sharded runs are compared over the first chunk.
    return [r for r in records if r["env_steps"] == 4096]


def test_seeds_sharded_over_four_devices_match_the_single_device_run(three_seeds, tmp_path):
    # Three seeds do not split over four devices: four seeds, of which 0-2 are compared.
    _finished_on_four_devices(_start_on_four_cpu_devices(TWO_CHUNKS + ["--num-seeds", "4"],
                                                         tmp_path / "four"))
    sharded = [r for r in _records(tmp_path / "four") if r["seed"] < 3]
    # Measured at d0eefc4: 2e-5 apart on a first-chunk eval return of 0.013 (of at most 50 per
    # episode) and 1.3e-4 relative on the value loss; the seed-sharded program sums in its order.
    _same(_first_chunk(sharded), _first_chunk(_records(three_seeds)), atol=1e-4, rtol=5e-3)


def test_envs_sharded_over_four_devices_match_the_single_device_run(tmp_path):
    sharded = _start_on_four_cpu_devices(TWO_CHUNKS, tmp_path / "sharded")  # beside this one
    assert R.main(TWO_CHUNKS + ["--run-dir", str(tmp_path / "single")]) == 0
    _finished_on_four_devices(sharded)
    _same(_first_chunk(_records(tmp_path / "sharded")), _first_chunk(_records(tmp_path / "single")))


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_hosts_with_distributed_match_the_single_process_run(tmp_path):
    """--distributed: two CPU processes (gloo) of one device each, the two seeds split over
    them, give the single process's metrics on two local devices (same sharding)."""
    args = [*TWO_CHUNKS, "--num-seeds", "2"]
    cpu = {**os.environ, "JAX_PLATFORMS": "cpu"}
    port = _free_port()
    hosts = [_start_trukan(args + ["--distributed", "--run-dir", str(tmp_path / "multi")],
                           {**cpu, "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                            "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(i),
                            "XLA_FLAGS": "--xla_force_host_platform_device_count=1"})
             for i in range(2)]
    # The single process runs beside them: three compiles share the two cores.
    single = _start_trukan(args + ["--run-dir", str(tmp_path / "single")],
                           {**cpu, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    outputs = [process.communicate(timeout=600) for process in hosts + [single]]
    assert [host.returncode for host in hosts] == [0, 0], outputs[0][1][-2000:]
    assert "on 2 device(s)" in outputs[0][0] and "eval return" in outputs[0][0]
    assert "RPO on" not in outputs[1][0] and "eval return" not in outputs[1][0], \
        "process 0 alone prints (gloo's own lines aside)"
    assert single.returncode == 0, outputs[2][1][-2000:]
    _same(_records(tmp_path / "multi"), _records(tmp_path / "single"))
    like = common.init_runners(R.make_train(common.parse_args(R.Config, args)[0]))
    chex.assert_trees_all_close(common_load(tmp_path / "multi", like).params,
                                common_load(tmp_path / "single", like).params, rtol=1e-5, atol=1e-6)


def test_distributed_without_a_run_dir_is_refused(capsys):
    assert R.main(SMALL + ["--distributed"]) == 2
    assert "--distributed needs --run-dir" in _error_line(capsys)


def test_distributed_into_an_existing_run_dir_is_refused_by_every_process(finished_run):
    """Process 1 alone, its coordinator never started: it must refuse the existing run dir
    itself (exit 2) instead of waiting for process 0, which is the one that would notice."""
    run_dir, _ = finished_run
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COORDINATOR_ADDRESS": f"localhost:{_free_port()}",
           "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    host = subprocess.run([sys.executable, str(ROOT / "rpo_trukan.py"), *SMALL, "--distributed",
                           "--run-dir", str(run_dir)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    assert host.returncode == 2
    assert "already exists" in host.stderr.strip().splitlines()[-1]
