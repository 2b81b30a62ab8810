"""Shared fixtures: compiled envs are expensive on the CPU, so tests share them per session."""

import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Many tests (and the subprocesses of the resume, sharding and multi-host tests) compile the
# same programs: a persistent compilation cache for the session lets them compile once.
# With pytest-xdist the workers share one cache (one directory per test run).
RUN_ID = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))
CACHE = Path(tempfile.gettempdir()) / f"trukan-jax-cache-{RUN_ID}"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# The suite compiles many small MJX programs and runs each briefly, so it is bound by XLA's
# compile time. LLVM's cheap pipeline compiles them about a quarter faster (measured on the
# 2-core CPU, beside a training run that shared it: 488 s -> 360 s for the four end-to-end
# tests), and XLA:CPU's older loop emitters instead of its fusion emitters about twice as fast
# again (the small CartpoleSwingup trainer's chunk: 12.2 s -> 5.6-7.9 s). Float semantics are
# unchanged (no fast-math either way); the subprocess tests inherit the flags, so both sides
# of each comparison compile alike.
FAST_COMPILE = (
    "--xla_llvm_disable_expensive_passes=true --xla_backend_optimization_level=0 "
    "--xla_cpu_use_fusion_emitters=false"
)
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

import contextlib  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

import common  # noqa: E402
import rpo_trukan  # noqa: E402

# Small CartpoleSwingup runs from the command line (test_resilience, test_sharding): 8 chunks
# of 4 iterations of 64 envs x 16 steps.
SMALL = [
    "--task",
    "CartpoleSwingup",
    "--num-envs",
    "64",
    "--unroll-length",
    "16",
    "--num-minibatches",
    "4",
    "--accumulate",
    "2",
    "--update-epochs",
    "1",
    "--hidden",
    "4",
    "--num-eval-envs",
    "2",
    "--episode-length",
    "50",
    "--eval-every",
    "4096",
    "--total-steps",
    str(8 * 4096),
]


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


# The smallest run that exercises the whole trainer: CartpoleBalance, 8 envs, two chunks of
# one 64-step batch (4 minibatches, 2 AdamW steps) and three evaluations (steps 0, 64, 128).
SMALL_RUN = dict(
    task="CartpoleBalance",
    num_envs=8,
    num_eval_envs=2,
    unroll_length=8,
    num_minibatches=4,
    accumulate=2,
    update_epochs=1,
    eval_every=64,
    total_steps=128,
)


def train_small(module, run_dir, **flags):
    """Train module's Config at SMALL_RUN (and flags) into run_dir through common.train:
    (cfg, final runner, run dir, what it printed)."""
    cfg = module.Config(**{**SMALL_RUN, **flags}, run_dir=str(run_dir))
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        runner, run_dir = common.train(module.make_train(cfg))
    return cfg, runner, run_dir, printed.getvalue()


def fresh_runners(module, cfg):
    """module's initial runners at cfg, built as common.train builds them (from empty trace
    caches, which it says why), so that init's program comes from the persistent cache."""
    trainer = module.make_train(cfg)
    jax.clear_caches()
    return common.init_runners(trainer)


# The edge curves each run drew into its edges.png, by run directory (trukan_run records them).
DRAWN_EDGES = {}


@pytest.fixture(scope="session")
def trukan_run(tmp_path_factory):
    """TruKAN-Learnable (hidden 6) at SMALL_RUN: the end-to-end test's TruKAN run, the
    finished run whose edges and video test_edges draws, and the run whose knots
    test_trukan checks (one compile for all; lr 1e-2 and 2 epochs so the knots move far).
    The curves its edges.png shows are kept in DRAWN_EDGES."""
    run_dir = tmp_path_factory.mktemp("trukan") / "run"
    draw = common.plot_edges

    def draw_and_keep(curves, out, *args, **kwargs):
        DRAWN_EDGES[Path(out).parent] = curves
        draw(curves, out, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(common, "plot_edges", draw_and_keep)
        return train_small(
            rpo_trukan, run_dir, hidden=6, learnable_knots=True, learning_rate=1e-2, update_epochs=2
        )


@pytest.fixture(scope="session")
def cartpole():
    """A 4-env CartpoleSwingup with a short time limit and its jitted step."""
    env = common.make_env("CartpoleSwingup", num_envs=4, episode_length=1000)
    return env, jax.jit(env.reset), jax.jit(env.step)


# make test runs three pytest-xdist workers with --dist loadgroup: a group is one unit of work,
# so its module fixtures are built once, on one worker. A group is a test file, except that
# the tests of the session's trukan_run (TruKAN's end-to-end test and test_edges' run) form
# their own; the longest units are handed out first (--no-loadscope-reorder keeps this order).
# Three workers on two cores: a worker waiting on a subprocess, tracing in Python or loading a
# cached program leaves a core idle, which the third fills (on 2 cores beside two training
# runs: 23m40s on two workers, 21m53s on three).
LONGEST_FIRST = [
    "test_sharding",
    "test_resilience",
    "test_core",
    "test_trukan",
    "test_baselines",
    "test_common",
    "trukan_run",
    "test_analyze",
    "test_edges",
    "test_bench",
    "test_brax_ppo",
]


def xdist_group(item) -> str:
    return "trukan_run" if "trukan_run" in item.fixturenames else item.module.__name__


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(xdist_group(item)))
    order = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: order.get(xdist_group(item), len(order)))


def fake_run(path, model, seed, offset):
    """A run directory of five evals, 1M steps apart, returning offset + 10 x the eval's index."""
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"task": "walk", "model": model, "seed": seed}))
    for step in range(1, 6):
        common.append_metrics(
            path,
            {"seed": seed, "env_steps": step * 1_000_000, "eval_return_mean": offset + 10.0 * step},
        )
