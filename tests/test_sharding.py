"""Seeds in one program, sharding over several CPU devices, and two hosts (--distributed):
each against the single-device run it must reproduce."""

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import chex
import pytest

import common
import rpo_trukan as R
from conftest import SMALL, free_port, fresh_runners

ROOT = Path(__file__).resolve().parents[1]
TWO_CHUNKS = [a if a != str(8 * 4096) else str(2 * 4096) for a in SMALL]


def _records(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def _same(
    records_a,
    records_b,
    keys=("eval_return_mean", "policy_loss", "value_loss", "entropy"),
    atol=1e-6,
    rtol=1e-4,
):
    for a, b in zip(records_a, records_b, strict=True):
        assert (a["seed"], a["env_steps"]) == (b["seed"], b["env_steps"])
        for key in keys:
            if key in a or key in b:  # the step-0 record holds the evaluation alone
                assert a[key] == pytest.approx(b[key], rel=rtol, abs=atol), key


def _start_trukan(args, env):
    """rpo_trukan.py in a process of its own, its output piped (read it with communicate)."""
    return subprocess.Popen(
        [sys.executable, str(ROOT / "rpo_trukan.py"), *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _start_on_cpu_devices(count, args, run_dir):
    return _start_trukan(
        args + ["--run-dir", str(run_dir)],
        {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": _xla_flags(count)},
    )


def _xla_flags(devices):
    """conftest's XLA_FLAGS (which these runs compile with too) and a CPU device count."""
    return f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count={devices}"


def _finished_on(count, process):
    stdout, stderr = process.communicate(timeout=900)
    assert process.returncode == 0, stderr[-2000:]
    assert f"on {count} device(s)" in stdout


def _first_chunk(records):
    # Sharded programs sum in another order; RL feedback grows those float differences
    # (measured: < 1e-4 after one chunk, up to 3e-2 on a near-zero loss after two), so the
    # sharded runs are compared over the first chunk.
    return [r for r in records if r["env_steps"] == 4096]


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """Two seeds split over two CPU devices in one process, started here and read when first
    needed (it compiles beside three_seeds): the sharded-seeds run, and the single-process
    reference of the two-host run (the same sharding)."""
    run_dir = tmp_path_factory.mktemp("two-devices") / "run"
    process = _start_on_cpu_devices(2, TWO_CHUNKS + ["--num-seeds", "2"], run_dir)
    finished = []

    def records():
        if not finished:
            _finished_on(2, process)
            finished.append(True)
        return run_dir, _records(run_dir)

    yield records
    process.kill()


@pytest.fixture(scope="module")
def three_seeds(tmp_path_factory, two_devices):
    """Three seeds in one program: its run directory and its console output."""
    run_dir = tmp_path_factory.mktemp("seeds") / "three"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert R.main(TWO_CHUNKS + ["--num-seeds", "3", "--run-dir", str(run_dir)]) == 0
    return run_dir, printed.getvalue()


@pytest.fixture(scope="module")
def seed_one(tmp_path_factory):
    """Seed 1 alone on one device: the reference of the three-seed and the env-sharded runs."""
    run_dir = tmp_path_factory.mktemp("seed-one") / "run"
    assert R.main(TWO_CHUNKS + ["--seed", "1", "--run-dir", str(run_dir)]) == 0
    return _records(run_dir)


def test_the_console_counts_env_steps_per_seed_as_the_header_and_the_last_line(three_seeds):
    lines = three_seeds[1].splitlines()
    assert any("= 8,192 steps per seed" in line for line in lines)  # the header
    progress = [line for line in lines if line.startswith("[")]
    assert [line.split("]")[0] for line in progress] == ["[  0.0%", "[ 50.0%", "[100.0%"]
    for line, step in zip(progress, (0, 4096, 8192), strict=True):
        assert f"steps {step:>12,} per seed" in line and "SPS over 3 seeds" in line, line
    assert "-> " in lines[-2] and "at step 8,192 (mean over seeds)" in lines[-2]


def test_each_seed_of_a_multi_seed_run_equals_its_single_seed_run(three_seeds, seed_one):
    records = _records(three_seeds[0])
    assert [(r["seed"], r["env_steps"]) for r in records] == [
        (s, step) for step in (0, 4096, 8192) for s in (0, 1, 2)
    ]
    # vmap's batched matmuls sum in another order than the single-seed program's, and RL
    # feedback grows the difference (measured at b8a74f5: 4e-4 relative on an eval return of
    # 0.0035 after two chunks, 2e-5 on the value loss); a seed mix-up is a different run.
    _same([r for r in records if r["seed"] == 1], seed_one, rtol=2e-3)
    assert records[0]["eval_return_mean"] != records[1]["eval_return_mean"], "seeds must differ"


def test_seeds_sharded_over_two_devices_match_the_single_device_run(two_devices, three_seeds):
    # One seed per device, compared with seeds 0 and 1 of the three-seed single-device run.
    sharded = two_devices()[1]
    single = [r for r in _records(three_seeds[0]) if r["seed"] < 2]
    # Measured at d0eefc4 (four seeds on four devices): 2e-5 apart on a first-chunk eval return
    # of 0.013 (of at most 50 per episode) and 1.3e-4 relative on the value loss; the
    # seed-sharded program sums in its order.
    _same(_first_chunk(sharded), _first_chunk(single), atol=1e-4, rtol=5e-3)


def test_envs_sharded_over_four_devices_match_the_single_device_run(seed_one, tmp_path):
    sharded = _start_on_cpu_devices(4, TWO_CHUNKS + ["--seed", "1"], tmp_path / "sharded")
    _finished_on(4, sharded)
    _same(_first_chunk(_records(tmp_path / "sharded")), _first_chunk(seed_one))


def test_two_hosts_with_distributed_match_the_single_process_run(two_devices, tmp_path):
    """--distributed: two CPU processes (gloo) of one device each, the two seeds split over
    them, give the single process's metrics on two local devices (same sharding)."""
    args = [*TWO_CHUNKS, "--num-seeds", "2"]
    cpu = {**os.environ, "JAX_PLATFORMS": "cpu"}
    port = free_port()
    hosts = [
        _start_trukan(
            args + ["--distributed", "--run-dir", str(tmp_path / "multi")],
            {
                **cpu,
                "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                "JAX_NUM_PROCESSES": "2",
                "JAX_PROCESS_ID": str(i),
                "XLA_FLAGS": _xla_flags(1),
            },
        )
        for i in range(2)
    ]
    outputs = [process.communicate(timeout=600) for process in hosts]
    assert [host.returncode for host in hosts] == [0, 0], outputs[0][1][-2000:]
    assert "on 2 device(s)" in outputs[0][0] and "eval return" in outputs[0][0]
    assert "RPO on" not in outputs[1][0] and "eval return" not in outputs[1][0], (
        "process 0 alone prints (gloo's own lines aside)"
    )
    single_dir, single = two_devices()
    _same(_records(tmp_path / "multi"), single)
    like = fresh_runners(R, common.parse_args(R.Config, args)[0])
    chex.assert_trees_all_close(
        common.load_checkpoint(tmp_path / "multi" / "checkpoint.npz", like)[0].params,
        common.load_checkpoint(single_dir / "checkpoint.npz", like)[0].params,
        rtol=1e-5,
        atol=1e-6,
    )
