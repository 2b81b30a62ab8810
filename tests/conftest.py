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
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      tempfile.mkdtemp(prefix="trukan-jax-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import jax  # noqa: E402
import pytest  # noqa: E402

import common  # noqa: E402


@pytest.fixture(scope="session")
def cartpole():
    """A 4-env CartpoleSwingup with a short time limit and its jitted step."""
    env = common.make_env("CartpoleSwingup", num_envs=4, episode_length=1000)
    return env, jax.jit(env.reset), jax.jit(env.step)
