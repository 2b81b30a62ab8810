"""What every rpo_*.py file uses and none of them defines: not the algorithm.

The vectorised MuJoCo Playground env (auto-reset from a pool of fresh starts, termination
and truncation flags), observation and reward normalisation, a jitted evaluator, the run
harness (CLI from a Config, the eval/checkpoint/log loop, resume, sharding, several hosts),
run directories and logging, atomic checkpoints, and the pictures a run draws at its end
(the Figure-2-style learning curve, its KAN edge functions). The commands that look at
finished runs (plot, table, edges, video) are analyze.py, which imports this file."""

from __future__ import annotations

import argparse
import concurrent.futures
import ctypes.util
import dataclasses
import functools
import importlib.metadata
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
import types
import typing
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# MuJoCo's headless OpenGL, read once when mujoco is first imported: EGL (the NVIDIA driver's on
# a GPU machine, Mesa's software llvmpipe on a CPU one), or OSMesa where no libEGL is installed.
os.environ.setdefault("MUJOCO_GL", "egl" if ctypes.util.find_library("EGL") else "osmesa")

# === Env =====================================================================================

HUMANOID_TASKS = {"stand": "HumanoidStand", "walk": "HumanoidWalk", "run": "HumanoidRun"}
EPISODE_LENGTH = 1000


def resolve_task(task: str) -> str:
    """Map `stand`/`walk`/`run` or any playground DM Control Suite name to its env name."""
    if task in HUMANOID_TASKS:
        return HUMANOID_TASKS[task]
    from mujoco_playground import registry  # only for the other names: a slow first import

    names = tuple(registry.dm_control_suite.ALL_ENVS)
    if task in names:
        return task
    raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join([*HUMANOID_TASKS, *names])}")


class EnvState(NamedTuple):
    inner: Any  # the playground State of every env, leading axis N
    t: jax.Array  # (N,) steps taken in the current episode
    episode_return: jax.Array  # (N,) return of the current episode so far
    key: jax.Array  # for the fresh starts
    pool: Any  # playground States of pool_size fresh resets (leading axis P), for the envs
    used: jax.Array  # () pool entries handed out since the last refill


class StepResult(NamedTuple):
    obs: jax.Array  # (N, obs) observation to act on next (already reset where done)
    reward: jax.Array  # (N,) NaN rewards are zeroed (the env flags them as terminated)
    terminated: jax.Array  # (N,) bool: a true end of the episode, do not bootstrap
    truncated: jax.Array  # (N,) bool: time limit hit, bootstrap from final_obs
    final_obs: jax.Array  # (N, obs) observation reached by this step, before any reset
    episode_return: jax.Array  # (N,) return of the episode that ended here, else 0
    episode_length: jax.Array  # (N,) length of the episode that ended here, else 0


@dataclasses.dataclass(frozen=True)
class VecEnv:
    """N playground envs stepped together with auto-reset and an episode time limit.

    Playground's DM Control envs terminate only on NaN physics, so episodes normally end by
    truncation at `episode_length` steps. The k-th env to finish since the last `refill` (once
    per rollout) restarts from entry k of a pool of pool_size fresh `env.reset`s (reused in
    order past its end): pool_size resets per refill, not a batched reset of all N envs at every
    step where one finishes (some DM Control resets step the physics hundreds of times).
    """

    name: str
    env: Any
    num_envs: int
    episode_length: int = EPISODE_LENGTH
    pool_size: int = 8

    @functools.cached_property
    def obs_size(self) -> int:
        # Playground's observation_size traces a whole env.reset on every read (a second and
        # more on the CPU; make_train and init read it seven times): read once per env.
        return int(self.env.observation_size)

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def reset(self, key: jax.Array, stagger: bool = False) -> tuple[EnvState, jax.Array]:
        """Reset every env. With stagger, each env's first time limit comes after a random
        number of steps, so envs are spread over the episode instead of in lockstep."""
        key, reset_key, stagger_key = jax.random.split(key, 3)
        inner = self.fresh_states(reset_key, self.num_envs)
        t = (
            jax.random.randint(stagger_key, (self.num_envs,), 0, self.episode_length)
            if stagger
            else jnp.zeros(self.num_envs, jnp.int32)
        )
        state = EnvState(inner, t, jnp.zeros(self.num_envs), key, None, None)
        return self.refill(state), _finite(inner.obs)

    def refill(self, state: EnvState) -> EnvState:
        """A new pool of pool_size fresh starts, each an env.reset with its own key."""
        key, pool_key = jax.random.split(state.key)
        return state._replace(
            key=key, pool=self.fresh_states(pool_key, self.pool_size), used=jnp.zeros((), jnp.int32)
        )

    def physics_step(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        """(next states, reward, terminated) of every env, without any reset. A NaN reward (NaN
        physics, mujoco_playground #240) must not reach the critic: it is zeroed and the episode
        ends there, as it does when the env flags NaN physics as done."""
        with _physics_precision():
            inner = jax.vmap(_traced_once(self.env.step))(inner, action)
        finite = jnp.isfinite(inner.reward)
        return inner, jnp.where(finite, inner.reward, 0.0), (inner.done > 0) | ~finite

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        inner, reward, terminated = self.physics_step(state.inner, action)
        final_obs = _finite(inner.obs)
        t = state.t + 1
        truncated = (t >= self.episode_length) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward

        slot = (state.used + jnp.cumsum(done) - 1) % self.pool_size  # k-th finished: entry k
        fresh = jax.tree_util.tree_map(lambda pool: pool[slot], state.pool)
        inner = _where_tree(done, fresh, inner)
        new_state = state._replace(
            inner=inner,
            t=jnp.where(done, 0, t),
            episode_return=jnp.where(done, 0.0, episode_return),
            used=state.used + done.sum(),
        )
        return new_state, StepResult(
            obs=_finite(inner.obs),
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            episode_return=jnp.where(done, episode_return, 0.0),
            episode_length=jnp.where(done, t, 0),
        )

    def fresh_states(self, key: jax.Array, count: int) -> Any:
        """count fresh env.resets, each with its own key."""
        with _physics_precision():
            return jax.vmap(_traced_once(self.env.reset))(jax.random.split(key, count))


def make_env(
    task: str,
    num_envs: int,
    impl: str = "jax",
    episode_length: int = EPISODE_LENGTH,
    refill_every: int = 1,
) -> VecEnv:
    """The vectorised env for `task` (stand/walk/run or any playground DM Control name): impl
    'jax' is pure MJX (the paper's), 'warp' needs warp-lang and a GPU; refill_every, the steps
    between the caller's `refill`s, sizes the pool of fresh starts."""
    if num_envs <= 0:
        raise ValueError(f"num_envs must be positive, got {num_envs}")
    name = resolve_task(task)
    # twice the episodes expected to end between refills (each env ends one every
    # episode_length steps), plus 8 for the spread of a staggered batch
    pool_size = math.ceil(2 * num_envs * refill_every / episode_length) + 8
    return VecEnv(
        name=name,
        env=_playground_env(name, impl),
        num_envs=num_envs,
        episode_length=episode_length,
        pool_size=pool_size,
    )


@functools.cache
def _playground_env(name: str, impl: str) -> Any:
    """The playground env, loaded once per process: a run's training and evaluation VecEnvs
    share it, and so the one trace of its reset and step (_traced_once)."""
    from mujoco_playground import registry

    env = registry.load(name, config_overrides={"impl": impl})
    if jax.process_count() > 1:
        # mjx.put_model puts the model on jax.devices()[0], which on every process but 0 is
        # another host's device (--distributed): put it on this host's own device instead.
        from mujoco import mjx

        env._mjx_model = mjx.put_model(env.mj_model, impl=impl, device=jax.local_devices()[0])
    return env


@functools.cache
def _traced_once(fn: Callable) -> Callable:
    """fn jitted, so that every program calling it (init, the rollout's steps and refills, the
    evaluator) reuses one Python trace: MJX's reset and step take seconds each to trace on the
    CPU. inline=True puts the traced ops into each program as before, so XLA compiles the same
    graph to the same numbers (a nested call would change its fusion)."""
    return jax.jit(fn, inline=True)


def _physics_precision():
    # TF32 matmuls on Ampere/Hopper destabilise MJX humanoids (mujoco_playground issue #86).
    return jax.default_matmul_precision("highest")


def _finite(x: jax.Array) -> jax.Array:
    # NaN physics must not reach the networks: the step is flagged terminated instead.
    return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def _where_tree(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(select, on_true, on_false)


# === Observation and reward normalisation ====================================================
# CleanRL's NormalizeObservation / NormalizeReward as pure functions: the statistics live in
# each rpo file's runner state.


class ObsStats(NamedTuple):
    """Running mean and variance (Welford / Chan's parallel merge) of the observations, or of
    the discounted return (a 1-vector) for scale_rewards."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def init_obs_stats(obs_size: int) -> ObsStats:
    return ObsStats(jnp.zeros(()), jnp.zeros(obs_size), jnp.zeros(obs_size))


def update_obs_stats(stats: ObsStats, obs: jax.Array) -> ObsStats:
    obs = obs.reshape(-1, obs.shape[-1])
    n = obs.shape[0]
    batch_mean = obs.mean(0)
    batch_m2 = ((obs - batch_mean) ** 2).sum(0)
    count = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * n / count
    m2 = stats.m2 + batch_m2 + delta**2 * stats.count * n / count
    return ObsStats(count, mean, m2)


def normalize_obs(stats: ObsStats, obs: jax.Array) -> jax.Array:
    var = jnp.where(stats.count > 1, stats.m2 / jnp.maximum(stats.count, 1), 1.0)
    return jnp.clip((obs - stats.mean) * jax.lax.rsqrt(var + 1e-8), -10.0, 10.0)


def scale_rewards(
    stats: ObsStats, discounted: jax.Array, rewards: jax.Array, done: jax.Array, gamma: float
):
    """CleanRL's NormalizeReward on a (T, N) rollout: rewards / std of the discounted return.
    discounted (N,) carries each env's running discounted return across rollouts (restarted
    where an episode ends); returns (stats, discounted, scaled rewards)."""

    def accumulate(running, step):
        reward, cut = step
        running = gamma * running + reward
        return jnp.where(cut, 0.0, running), running

    discounted, returns = jax.lax.scan(accumulate, discounted, (rewards, done))
    stats = update_obs_stats(stats, returns[..., None])
    std = jnp.sqrt(stats.m2[0] / jnp.maximum(stats.count, 1) + 1e-8)
    return stats, discounted, rewards / std


# === Evaluation ==============================================================================

PolicyFn = Callable[[Any, jax.Array, jax.Array], jax.Array]  # (params, obs, key) -> action


def make_evaluator(env: VecEnv, policy_fn: PolicyFn) -> Callable[[Any, jax.Array], dict]:
    """A jitted `evaluate(params, key)`: one episode in each of env.num_envs envs, to its
    termination or env.episode_length steps. It returns mean/std/min/max episode return, mean
    episode length and, under "episode", the first env's raw observations and qpos at every
    step with its length (for edges and video: no extra program, a few kB per evaluation)."""

    def evaluate(params: Any, key: jax.Array) -> dict:
        key, reset_key = jax.random.split(key)
        n = env.num_envs
        start = (
            env.fresh_states(reset_key, n),
            jnp.ones(n, bool),
            jnp.zeros(n),
            jnp.zeros(n, jnp.int32),
        )

        def step(carry, step_key):
            inner, alive, totals, lengths = carry
            obs = _finite(inner.obs)
            seen = (obs[0], inner.data.qpos[0])
            action = policy_fn(params, obs, step_key)
            inner, reward, terminated = env.physics_step(inner, action)
            totals = totals + jnp.where(alive, reward, 0.0)
            lengths = lengths + alive
            alive = alive & ~terminated
            return (inner, alive, totals, lengths), seen

        step_keys = jax.random.split(key, env.episode_length)
        (_, _, totals, lengths), (obs, qpos) = jax.lax.scan(step, start, step_keys)
        return {
            "episode": {"obs": obs, "qpos": qpos, "length": lengths[0]},
            "eval_return_mean": totals.mean(),
            "eval_return_std": totals.std(),
            "eval_return_min": totals.min(),
            "eval_return_max": totals.max(),
            "eval_length_mean": lengths.mean(),
        }

    return jax.jit(evaluate)


# === Network sizing ==========================================================================
# Each rpo file's choose_hidden: the width at which its networks fit the paper's budgets.


def count_params(tree: Any, leave_out: tuple[str, ...] = ()) -> int:
    """Parameters in a pytree of arrays, skipping the leaves whose dict key is in leave_out."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return sum(
        int(np.prod(x.shape))
        for path, x in leaves
        if getattr(path[-1], "key", None) not in leave_out
    )


def width_for_budget(sizes_at: Callable[[int], tuple[int, int]], targets: tuple[int, int]) -> int:
    """The hidden width whose (policy, value) counts sizes_at(width) are nearest (summed
    relative error) the targets. Every count is a quadratic in the width (edges between
    hidden layers grow as h^2), so three real inits fix it and the search costs nothing."""
    samples = np.array([sizes_at(h) for h in (1, 2, 3)], float)
    fits = [np.polyfit([1, 2, 3], samples[:, j], 2) for j in range(2)]
    widths = np.arange(2, 1025)
    error = sum(
        np.abs(np.polyval(fit, widths) / target - 1)
        for fit, target in zip(fits, targets, strict=True)
    )
    return int(widths[np.argmin(error)])


# === Run directories and logging =============================================================


class CheckpointError(Exception):
    """A run directory or checkpoint is missing, damaged or not what the caller expects."""


def refuse_existing_run_dir(run_dir: str | os.PathLike) -> None:
    """FileExistsError if `run_dir` exists and holds anything."""
    path = Path(run_dir)
    if path.exists() and any(path.iterdir()):
        raise FileExistsError(
            f"run directory {path} already exists; choose another --run-dir"
            " or pass --resume to continue it"
        )


def create_run_dir(run_dir: str | os.PathLike, config: dict) -> Path:
    """Make a new run directory and write config.json; refuse to reuse an existing one."""
    refuse_existing_run_dir(run_dir)
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return path


# The packages whose versions change what a run computes.
PROVENANCE_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "playground")


def git_state(directory: Path) -> dict:
    """The commit checked out in `directory` and whether its tracked files differ from it."""

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(directory), *args], capture_output=True, text=True, timeout=30
        )
        if done.returncode:
            raise OSError(done.stderr.strip())
        return done.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):  # no git, or not a checkout
        return {"commit": "not a git checkout", "dirty": None}
    return {"commit": commit, "dirty": dirty}


def package_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def provenance(code_file: str | os.PathLike) -> dict:
    """Where a run came from: the commit of the checkout holding code_file (dirty: its
    tracked files had uncommitted changes), the package versions, the backend, the devices
    and hosts, and the command line of the process."""
    return {
        **git_state(Path(code_file).resolve().parent),
        "packages": {name: package_version(name) for name in PROVENANCE_PACKAGES},
        "python": platform.python_version(),
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "device_count": jax.device_count(),
        "host_count": jax.process_count(),
        "argv": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def record_resume(run_dir: Path, code_file: str | os.PathLike) -> None:
    """Add this process's provenance to config.json's "resumed" list (atomically)."""
    path = run_dir / "config.json"
    config = json.loads(path.read_text())
    config.setdefault("resumed", []).append(provenance(code_file))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_run_config(run_dir: Path) -> dict:
    """RUN_DIR/config.json: the flags and what run_config derived from them."""
    path = run_dir / "config.json"
    if not path.exists():
        raise CheckpointError(f"{run_dir} is not a run directory ({path} does not exist)")
    return json.loads(path.read_text())


def append_metrics(run_dir: str | os.PathLike, record: dict) -> None:
    """Append one JSON object (numbers made plain floats) to RUN_DIR/metrics.jsonl."""
    with open(Path(run_dir) / "metrics.jsonl", "a") as f:
        f.write(_metrics_line(record))


def write_metrics(run_dir: str | os.PathLike, records: list[dict]) -> None:
    """Replace RUN_DIR/metrics.jsonl with these records, atomically (used on resume)."""
    path = Path(run_dir) / "metrics.jsonl"
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(_metrics_line(r) for r in records))
    os.replace(tmp, path)


def _metrics_line(record: dict) -> str:
    return json.dumps({k: plain(v) for k, v in record.items()}) + "\n"


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plain(value: Any) -> Any:
    """A JSON-able Python value for a number, array or string."""
    if isinstance(value, (str, bool, type(None))):
        return value
    array = np.asarray(value)
    return array.item() if array.ndim == 0 else array.tolist()


class Progress:
    """Console lines with percent done, env steps per seed, steps/s, ETA and eval return."""

    def __init__(self, total_steps: int, start_step: int = 0, num_seeds: int = 1):
        self.total_steps = total_steps  # per seed, as every count here
        self.start_step = start_step
        self.num_seeds = num_seeds
        self.start_time = time.time()

    def line(self, env_steps: int, records: list[dict] | None = None) -> str:
        """records: one eval record per seed (eval_text); None: a chunk whose evaluation runs
        with a later batch (--eval-batch)."""
        sps = self.sps(env_steps)
        # no steps yet (the step-0 eval, Brax PPO's first eval): no rate, no ETA
        eta = (
            format_seconds((self.total_steps - env_steps) * self.num_seeds / sps)
            if sps > 0
            else "?"
        )
        per_seed = " per seed" if self.num_seeds > 1 else ""
        over = f" over {self.num_seeds} seeds" if self.num_seeds > 1 else ""
        evaluation = eval_text(records) if records else "evaluated with its batch"
        return (
            f"[{100.0 * env_steps / self.total_steps:5.1f}%] steps {env_steps:>12,}{per_seed} | "
            f"{sps:>9,.0f} SPS{over} | ETA {eta} | {evaluation}"
        )

    def sps(self, env_steps: int, now: float | None = None) -> float:
        """Env steps per second, summed over the seeds, from the start (or the resume) to now
        (default: this moment)."""
        now = time.time() if now is None else now
        return (env_steps - self.start_step) * self.num_seeds / max(now - self.start_time, 1e-9)


def eval_text(records: list[dict]) -> str:
    """records: one eval record per seed. With one seed the ± is the spread of its evaluation
    episodes; with several it is the spread of the seeds' mean returns."""
    returns = np.array([r["eval_return_mean"] for r in records])
    spread = (
        f"± {records[0].get('eval_return_std', 0.0):.2f} over episodes"
        if len(records) == 1
        else f"± {returns.std():.2f} over {len(records)} seeds"
    )
    return f"eval return {returns.mean():8.2f} {spread}"


def format_seconds(seconds: float) -> str:
    hours, rest = divmod(max(0, int(round(seconds))), 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


# === Several hosts ===========================================================================


def init_distributed() -> None:
    """Join a multi-host run (--distributed): on SLURM, Open MPI, Kubernetes or Cloud TPU the
    cluster is detected; by hand, set JAX_COORDINATOR_ADDRESS (host:port of process 0),
    JAX_NUM_PROCESSES and JAX_PROCESS_ID on every host. CPU processes talk through gloo."""
    count = os.environ.get("JAX_NUM_PROCESSES")
    index = os.environ.get("JAX_PROCESS_ID")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        num_processes=int(count) if count else None, process_id=int(index) if index else None
    )
    # Arrays made without a device (the env's model, the inits) must stay on this host.
    jax.config.update("jax_default_device", jax.local_devices()[0])


def is_main_process() -> bool:
    """Only process 0 writes files and console lines; every process computes."""
    return jax.process_index() == 0


def put_global(tree: Any, shardings: Any) -> Any:
    """device_put that also works across hosts: every process holds the same full host
    values and hands each of its own devices its shard."""
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def put(x, sharding):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree, shardings)


def fetch(tree: Any) -> Any:
    """The full value of every leaf as numpy, in every process (an all-gather across hosts)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


# === Checkpoints =============================================================================


# The mjx.Data fields that the next mjx.step reads (MuJoCo's integration state, the controls
# and applied forces, and the constraint solver's warm start). The step's forward pass
# recomputes every other field (kinematics, inertia, contacts, constraint Jacobians: 97% of a
# humanoid's 30.5 kB of mjx.Data per env) before using it, so checkpoints leave them out.
MJX_STATE_FIELDS = (
    "time",
    "qpos",
    "qvel",
    "act",
    "history",
    "plugin_state",
    "qacc_warmstart",
    "ctrl",
    "qfrc_applied",
    "xfrc_applied",
    "eq_active",
    "mocap_pos",
    "mocap_quat",
    "userdata",
)


def _is_mjx_data(x: Any) -> bool:
    from mujoco import mjx

    return isinstance(x, mjx.Data)


def resume_state(tree: Any) -> Any:
    """`tree` with every mjx.Data cut down to a dict of its MJX_STATE_FIELDS."""
    return jax.tree_util.tree_map(
        lambda x: {f: getattr(x, f) for f in MJX_STATE_FIELDS} if _is_mjx_data(x) else x,
        tree,
        is_leaf=_is_mjx_data,
    )


def with_resume_state(like: Any, state: Any) -> Any:
    """`like` with the values of `state` (a resume_state tree) put in; the fields that the
    next step recomputes keep like's values."""
    return jax.tree_util.tree_map(
        lambda x, s: x.replace(**s) if _is_mjx_data(x) else s, like, state, is_leaf=_is_mjx_data
    )


def save_checkpoint(path: str | os.PathLike, tree: Any, meta: dict) -> None:
    """Write a pytree of arrays (MuJoCo states as their resume_state) plus a JSON-able dict to
    one .npz file, atomically: a temporary file beside it, flushed to disk and renamed over
    `path`, so a kill at any moment leaves the previous file intact."""
    path = Path(path)
    leaves = jax.tree_util.tree_flatten_with_path(resume_state(tree))[0]
    arrays = {f"leaf{i}": np.asarray(leaf) for i, (_, leaf) in enumerate(leaves)}
    names = [jax.tree_util.keystr(key_path) for key_path, _ in leaves]
    header = json.dumps({"meta": meta, "leaf_names": names})
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, __header__=np.frombuffer(header.encode(), np.uint8), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_checkpoint(path: str | os.PathLike, like: Any) -> tuple[Any, dict]:
    """(tree, meta) of a checkpoint read into the structure of `like` (a tree, or a function
    that builds one, called once the file has been read); MuJoCo states get the saved fields
    and like's values for the rest (resume_state). CheckpointError, naming the file, when it is
    missing, truncated or corrupt, or its leaves differ from like's in names, shapes or dtypes."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["__header__"]).decode())
            stored = [data[f"leaf{i}"] for i in range(len(header["leaf_names"]))]
    except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({err})") from err

    full = like() if callable(like) else like
    expected, treedef = jax.tree_util.tree_flatten_with_path(resume_state(full))
    names = [jax.tree_util.keystr(key_path) for key_path, _ in expected]
    if names != header["leaf_names"]:
        raise CheckpointError(
            f"checkpoint {path} holds a different tree than expected "
            f"({len(header['leaf_names'])} leaves, expected {len(names)})"
        )
    for name, (_, want), got in zip(names, expected, stored, strict=True):
        if not hasattr(want, "dtype"):  # like may hold shapes (jax.eval_shape) or arrays
            want = np.asarray(want)
        if tuple(want.shape) != got.shape or want.dtype != got.dtype:
            raise CheckpointError(
                f"checkpoint {path}: leaf {name} is {got.dtype}{list(got.shape)},"
                f" expected {want.dtype}{list(want.shape)}"
            )
    tree = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in stored])
    return with_resume_state(full, tree), header["meta"]


def load_run_checkpoint(run_dir: Path, like: Any, model: str) -> tuple[Any, dict]:
    """RUN_DIR/checkpoint.npz read into like's structure (load_checkpoint), refused unless
    `model` wrote it."""
    path = run_dir / "checkpoint.npz"
    runner, meta = load_checkpoint(path, like)
    if meta.get("model") != model:
        raise CheckpointError(f"checkpoint {path} is from {meta.get('model')}, not {model}")
    return runner, meta


# === Run harness =============================================================================
# The host-side loop every rpo_*.py file hands its Config and make_train to. What it needs of
# an rpo file (the RPO core's flags, not its network):
# - PRESETS, {name: {flag: value}} (merge_presets), and a frozen Config dataclass whose fields
#   carry their help text (metadata "help", optionally "choices"), among them the core's task,
#   preset, seed, num_seeds, total_steps, num_envs, num_eval_envs, eval_every, eval_batch,
#   unroll_length, num_minibatches, accumulate, update_epochs, target_kl, episode_length,
#   min_std, max_std, zeta, policy_lr_scale, hidden, learning_rate and run_dir (validate_flags
#   checks them on the resolved config), and the properties batch_size and iterations_per_chunk;
# - make_train(cfg) -> a Trainer with cfg (the resolved config), env (a VecEnv), hidden, model
#   (its name), sizes ({policy_params, value_params, knot_params} for config.json),
#   init(key) -> runner, train_chunk(runner) -> (runner, metrics) and evaluate(runner, key)
#   -> metrics with an "episode";
# - a runner: a NamedTuple with params ({"actor": ..., "critic": ...}), obs_stats (an
#   ObsStats), env_state and obs (sharded on the env axis when one seed is split over
#   devices); its MuJoCo states are checkpointed as resume_state;
# - optionally edge_functions(layer, x, cfg), for edges.png (the KAN files).

CLI_ERRORS = (
    ValueError,
    FileNotFoundError,
    FileExistsError,
    KeyError,
    json.JSONDecodeError,
    CheckpointError,
    FloatingPointError,
)


def report_error(err: Exception) -> int:
    """Every command's way out on bad input: one `error:` line on stderr, exit code 2."""
    print(f"error: {err}", file=sys.stderr)
    return 2


def flag(default, help_text: str, **kwargs):
    """A Config field with its --help text (and, as kwargs, argparse choices)."""
    return dataclasses.field(default=default, metadata={"help": help_text, **kwargs})


def flag_name(field_name: str) -> str:
    """The command-line spelling of a Config field: num_envs -> --num-envs."""
    return "--" + field_name.replace("_", "-")


def validate_flags(cfg: Any) -> None:
    """ValueError with one clear sentence for shared flags that cannot run, on a resolved
    config (the network's own flags are each rpo file's validate_network)."""
    resolve_task(cfg.task)
    for name in (
        "num_seeds",
        "total_steps",
        "num_envs",
        "num_eval_envs",
        "eval_every",
        "eval_batch",
        "unroll_length",
        "num_minibatches",
        "accumulate",
        "update_epochs",
        "episode_length",
    ):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{flag_name(name)} must be positive, got {getattr(cfg, name)}")
    if cfg.batch_size % cfg.num_minibatches:
        raise ValueError(
            f"num_envs x unroll_length = {cfg.batch_size} is not divisible into "
            f"{cfg.num_minibatches} minibatches"
        )
    if cfg.num_minibatches % cfg.accumulate:
        raise ValueError(
            f"--num-minibatches {cfg.num_minibatches} is not a multiple of "
            f"--accumulate {cfg.accumulate}"
        )
    if cfg.target_kl < 0:
        raise ValueError(f"--target-kl must be >= 0 (0: off), got {cfg.target_kl}")
    if cfg.policy_lr_scale <= 0:
        raise ValueError(f"--policy-lr-scale must be positive, got {cfg.policy_lr_scale}")
    if not 0 < cfg.min_std < cfg.max_std:
        raise ValueError(f"need 0 < --min-std < --max-std, got {cfg.min_std}, {cfg.max_std}")
    if cfg.hidden is not None and cfg.hidden <= 0:
        raise ValueError(f"--hidden must be positive, got {cfg.hidden}")


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # one clear line and exit code 2, no usage dump
        self.exit(2, f"error: {message} (see --help)\n")

    def refuse_abbreviations(self, argv: list[str]) -> None:
        """An unknown --flag that begins a known one: say which one it abbreviates."""
        known = [s for action in self._actions for s in action.option_strings]
        for arg in argv:
            word = arg.split("=")[0]
            if not word.startswith("--") or word in known:
                continue
            longer = [s for s in known if s.startswith(word)]
            if longer:
                self.error(
                    f"{word} is not a flag (abbreviations are refused): write it in full, "
                    f"e.g. {longer[0]}"
                )


def merge_presets(core: dict[str, dict], network: dict[str, dict]) -> dict[str, dict]:
    """Each preset's core flags (the same in every rpo file) plus what it sets in a network."""
    return {name: {**values, **network.get(name, {})} for name, values in core.items()}


def preset_help(presets: dict[str, dict]) -> str:
    """--preset's help text: each preset's name and the flags it sets."""

    def as_flags(values: dict) -> str:
        words = []
        for name, value in values.items():
            if isinstance(value, bool):
                words.append(flag_name(name) if value else "--no-" + flag_name(name)[2:])
            else:
                words.append(f"{flag_name(name)} {value}")
        return " ".join(words)

    return "flag values set together, an explicit flag wins; " + "; ".join(
        f"{name}: {as_flags(values) or 'the defaults shown here'}"
        for name, values in presets.items()
    )


def field_parser_type(hint: Any) -> type:
    """The argparse type of a Config field's annotation: int, float, bool or str, with
    `X | None` read as X (None is only ever a default, never typed on the command line)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        (hint,) = [arg for arg in typing.get_args(hint) if arg is not type(None)]
    if hint not in (int, float, bool, str):
        raise TypeError(f"a Config field must be int, float, bool or str (or X | None), got {hint}")
    return hint


def config_parser(config_cls: type, description: str, defaults: dict) -> argparse.ArgumentParser:
    """One flag per Config field with its help text; defaults maps field name -> default
    (argparse.SUPPRESS everywhere: only the flags given appear in the parsed namespace)."""
    parser = OneLineParser(
        description=description,
        allow_abbrev=False,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--resume",
        default=None,
        metavar="RUN_DIR",
        help="continue this run from its checkpoint (its saved flags are used)",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host run: jax.distributed.initialize() first (docs/design.md); "
        "needs --run-dir or --resume on a filesystem every host sees",
    )
    hints = typing.get_type_hints(config_cls)
    for field in dataclasses.fields(config_cls):
        kind = field_parser_type(hints[field.name])
        if kind is bool:
            how = {"action": argparse.BooleanOptionalAction}
        else:
            how = {"type": kind, "choices": field.metadata.get("choices")}
        parser.add_argument(
            flag_name(field.name), default=defaults[field.name], help=field.metadata["help"], **how
        )
    return parser


def parse_args(
    config_cls: type,
    argv: list[str] | None = None,
    description: str = "",
    presets: dict[str, dict] | None = None,
) -> tuple[Any, dict, str | None, bool]:
    """(config, the flags given explicitly, --resume RUN_DIR or None, --distributed).
    --preset NAME (a Config field) makes presets[NAME]'s values the defaults, so a flag given
    explicitly still wins. Abbreviated flags are refused: argparse would take --total-step
    for --total-steps, and a resumed run must know exactly which flags were given."""
    argv = sys.argv[1:] if argv is None else argv
    defaults = {field.name: field.default for field in dataclasses.fields(config_cls)}
    parser = config_parser(config_cls, description, defaults)
    parser.refuse_abbreviations(argv)
    if presets:
        chosen, _ = parser.parse_known_args(argv)  # first pass: which preset
        parser.set_defaults(**presets[chosen.preset])
    args = vars(parser.parse_args(argv))
    resume = args.pop("resume")
    distributed = args.pop("distributed")
    suppressed = {name: argparse.SUPPRESS for name in defaults}
    given = vars(config_parser(config_cls, description, suppressed).parse_args(argv))
    given = {name: args[name] for name in given if name in defaults}  # the resolved values
    return config_cls(**args), given, resume, distributed


# Flags that may differ when a run is resumed: where it lives, how long it goes on and how many
# evaluations run together (each evaluates what it would alone).
RESUMABLE_CHANGES = ("run_dir", "total_steps", "eval_batch")
# What config.json holds besides the flags (see run_config).
DERIVED_KEYS = {
    "model",
    "algorithm",
    "hidden",
    "policy_params",
    "value_params",
    "knot_params",
    "preset_flags",
    "provenance",
    "resumed",
}


def resume_config(config_cls: type, run_dir: Path, overrides: dict) -> tuple[Any, str]:
    """(the saved Config of run_dir with the explicitly given flags checked against it, the
    saved model name)."""
    saved = read_run_config(run_dir)
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(saved) - DERIVED_KEYS - names)
    if saved.get("model") is None or unknown:
        raise CheckpointError(
            f"cannot resume: {run_dir} was written by another model "
            f"({saved.get('model')}) or an older version of this file, not by this one "
            f"(flags this file does not have: {', '.join(unknown) or 'none'})"
        )
    cfg = config_cls(**{k: saved[k] for k in names if k in saved})
    for name, value in overrides.items():
        if name not in RESUMABLE_CHANGES and value != getattr(cfg, name):
            raise ValueError(
                f"{flag_name(name)} {value} differs from the resumed run's "
                f"{getattr(cfg, name)}; only {', '.join(RESUMABLE_CHANGES)} may change"
            )
    cfg = dataclasses.replace(
        cfg, **{k: v for k, v in overrides.items() if k in RESUMABLE_CHANGES}, run_dir=str(run_dir)
    )
    return cfg, saved["model"]


def algorithm_module(trainer: Any):
    """The rpo_*.py module that built `trainer` (its Config's module)."""
    return sys.modules[type(trainer.cfg).__module__]


def run_config(trainer: Any) -> dict:
    """What config.json records: every flag plus the derived model, the rpo file that ran it
    (for `edges` and `video`), the width, the counts, the flags its preset set and where the
    run came from (provenance)."""
    module = algorithm_module(trainer)
    return {
        **dataclasses.asdict(trainer.cfg),
        "model": trainer.model,
        "algorithm": Path(module.__file__).stem,
        "hidden": trainer.hidden,
        **trainer.sizes,
        "preset_flags": module.PRESETS[trainer.cfg.preset],
        "provenance": provenance(module.__file__),
    }


def check_finite(metrics: dict, params: Any, env_steps: int, run_dir: Path) -> None:
    """Stop the run, naming the step and what went bad, before anything is saved."""
    bad = sorted(k for k, v in metrics.items() if not np.isfinite(v).all())
    if not all(np.isfinite(x).all() for x in jax.tree_util.tree_leaves(params)):
        bad.append("parameters")
    if bad:
        raise FloatingPointError(
            f"non-finite {', '.join(bad)} in the chunk ending at env step "
            f"{env_steps:,}; the last good checkpoint is kept in {run_dir}"
        )


def seed_sharding(cfg: Any, runner: Any) -> tuple[Any, Any]:
    """(runner sharding, replicated sharding): how the (seeds, ...) state lies on the devices.

    With several devices the seed axis is split over them when it divides evenly, else (one
    seed) the env axis is; the rest is replicated. jit then runs each shard where it lies,
    and XLA inserts the gradient all-reduce where envs are split: no hand-written collectives.
    """
    devices = jax.devices()
    if len(devices) == 1:
        # No mesh: its axes enter the type of every traced value, so the env's reset and step
        # traced for init (before the runner is placed) would be traced again (_traced_once).
        one = jax.sharding.SingleDeviceSharding(devices[0])
        return jax.tree_util.tree_map(lambda _: one, runner), one
    mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
    by_seed, by_env, replicated = (
        jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*axes))
        for axes in (("devices",), (None, "devices"), ())
    )
    if cfg.num_seeds % len(devices) == 0:
        return jax.tree_util.tree_map(lambda _: by_seed, runner), replicated
    if cfg.num_seeds == 1 and cfg.num_envs % len(devices) == 0:

        def env_leaf(x):  # (seed, env, ...) leaves are split on the env axis
            return by_env if x.ndim >= 2 and x.shape[1] == cfg.num_envs else replicated

        on_envs = {
            "env_state": jax.tree_util.tree_map(env_leaf, runner.env_state),
            "obs": env_leaf(runner.obs),
        }  # the rest (params, optimiser, keys) replicated
        return jax.tree_util.tree_map(lambda _: replicated, runner)._replace(**on_envs), replicated
    raise ValueError(
        f"--num-seeds {cfg.num_seeds} and --num-envs {cfg.num_envs} cannot be "
        f"split over {len(devices)} devices"
    )


def steps_per_chunk(cfg: Any) -> int:
    """Env steps per seed between two evaluations."""
    return cfg.iterations_per_chunk * cfg.batch_size


def num_chunks(cfg: Any) -> int:
    """Chunks of iterations_per_chunk batches (one eval each) that cover total_steps."""
    return max(1, math.ceil(cfg.total_steps / steps_per_chunk(cfg)))


def eval_keys(cfg: Any, chunks_done: int) -> jax.Array:
    """(num_seeds, 2): the keys of the evaluation after chunks_done chunks, one per seed.
    The run's evaluations and analyze.py's replay of one use these same keys."""
    seeds = jnp.arange(cfg.seed, cfg.seed + cfg.num_seeds)
    keys = jax.vmap(lambda seed: jax.random.PRNGKey(seed + 1_000_003))(seeds)
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, chunks_done)


def init_runners(trainer: Any) -> Any:
    """Runner states of all seeds stacked on a leading axis: seed s uses PRNGKey(seed + s).
    Seed after seed (lax.map): a vmapped batch of QRs can deadlock the CPU (docs/design.md)."""
    cfg = trainer.cfg
    keys = jnp.stack([jax.random.PRNGKey(cfg.seed + s) for s in range(cfg.num_seeds)])
    return jax.jit(lambda keys: jax.lax.map(trainer.init, keys))(keys)


class Pending(NamedTuple):
    """A chunk's state awaiting its evaluation (--eval-batch): what the evaluation reads and
    what its records say of the chunk."""

    chunks_done: int
    policy: tuple  # (params, obs_stats) of every seed, as numpy
    metrics: dict
    timing: dict  # wall_time, sps and train_seconds at the chunk's end


class RunLog:
    """A run's records and files: after each chunk checks it and keeps what its evaluation
    needs; every --eval-batch chunks (and after the last) evaluates them together, then logs
    and checkpoints. It keeps every record (history) and the last evaluation's episode and
    state (for the edges picture). Process 0 alone writes."""

    def __init__(
        self,
        trainer: Any,
        run_dir: Path,
        config: dict,
        history: list[dict],
        evaluate: Callable,
        sharding: Any,
        compile_seconds: float,
        start: float,
    ):
        self.cfg = trainer.cfg
        self.run_dir = run_dir
        self.config = config
        self.history = history
        self.evaluate = evaluate
        self.sharding = sharding
        self.compile_seconds = compile_seconds
        self.start = start
        self.writes = is_main_process()
        self.episode = None  # the last evaluation's first episode, for edges.png
        self.runner = None  # the state of the last checkpoint
        self.pending: list[Pending] = []
        done = history[-1]["env_steps"] if history else 0
        total = num_chunks(self.cfg) * steps_per_chunk(self.cfg)
        self.progress = Progress(total, done, self.cfg.num_seeds)

    def log(self, *args, **kwargs) -> None:
        if self.writes:
            print(*args, **kwargs)

    def record(self, runner: Any, chunks_done: int, metrics: dict, train_seconds: float) -> None:
        """Check the state after chunks_done chunks and keep its policy for its evaluation;
        evaluate, checkpoint and log once --eval-batch of them wait, or after the last chunk."""
        cfg = self.cfg
        env_steps = chunks_done * steps_per_chunk(cfg)
        policy = fetch((runner.params, runner.obs_stats))
        check_finite(metrics, policy[0], env_steps, self.run_dir)
        now = time.time()
        timing = {
            "wall_time": now - self.start,
            "sps": self.progress.sps(env_steps, now),
            "train_seconds": train_seconds,
        }
        self.pending.append(Pending(chunks_done, policy, metrics, timing))
        if cfg.eval_batch > 1:
            self.log(self.progress.line(env_steps), flush=True)
        if len(self.pending) == cfg.eval_batch or chunks_done == num_chunks(cfg):
            self.evaluate_pending(runner)

    def evaluate_pending(self, runner: Any) -> None:
        """Evaluate the waiting chunks' policies in one program (padded to --eval-batch with
        the last), record each as after its own chunk, then checkpoint `runner`."""
        cfg, pending = self.cfg, self.pending
        self.pending = []
        eval_start = time.time()
        inputs = evaluation_inputs(
            cfg, [p.policy for p in pending], [p.chunks_done for p in pending], self.sharding
        )
        stats = fetch(self.evaluate(runner, *inputs))
        self.episode = jax.tree_util.tree_map(lambda x: x[len(pending) - 1], stats.pop("episode"))
        eval_seconds = (time.time() - eval_start) / len(pending)
        self.runner = fetch(resume_state(runner))  # what a checkpoint keeps
        evaluations = [
            self.chunk_records(chunk, {k: v[i] for k, v in stats.items()}, eval_seconds)
            for i, chunk in enumerate(pending)
        ]
        records = [record for seeds in evaluations for record in seeds]
        self.history.extend(records)
        if self.writes:
            save_checkpoint(
                self.run_dir / "checkpoint.npz",
                self.runner,
                {
                    "env_steps": records[-1]["env_steps"],
                    "model": self.config["model"],
                    "config": dataclasses.asdict(cfg),
                    "metrics": self.history,
                },
            )
            for record in records:
                append_metrics(self.run_dir, record)
        for seeds in evaluations:
            self.log_evaluation(seeds)

    def chunk_records(self, chunk: Pending, stats: dict, eval_seconds: float) -> list[dict]:
        """A record per seed of a chunk and its evaluation's stats (leaves (seeds, ...))."""
        cfg = self.cfg
        return [
            {
                "seed": cfg.seed + s,
                "env_steps": chunk.chunks_done * steps_per_chunk(cfg),
                "wall_time": chunk.timing["wall_time"],
                "sps": chunk.timing["sps"],
                "compile_seconds": self.compile_seconds,
                "train_seconds": chunk.timing["train_seconds"],
                "eval_seconds": eval_seconds,
                "learning_rate": cfg.learning_rate,
                "device": jax.devices()[0].device_kind,
                **{k: plain(v[s]) for k, v in {**stats, **chunk.metrics}.items()},
            }
            for s in range(cfg.num_seeds)
        ]

    def log_evaluation(self, records: list[dict]) -> None:
        """One evaluation's console lines: with --eval-batch 1 the chunk's progress line, else
        a line of its own (the chunk's progress line came when it ended); a line per seed."""
        env_steps = records[0]["env_steps"]
        if self.cfg.eval_batch == 1:
            self.log(self.progress.line(env_steps, records), flush=True)
        else:
            self.log(f"    after step {env_steps:>12,}: {eval_text(records)}", flush=True)
        if self.cfg.num_seeds > 1:
            for record in records:
                self.log(
                    f"    seed {record['seed']}: eval return {record['eval_return_mean']:.2f}"
                    f" ± {record['eval_return_std']:.2f} over its episodes"
                )


def evaluation_inputs(cfg: Any, policies: list, chunks: list[int], sharding: Any) -> tuple:
    """(params, obs_stats, keys) on the devices: the policies ((params, obs_stats) host trees)
    evaluated after these chunks and their evaluations' keys, stacked and padded to
    --eval-batch with the last: what the evaluate program takes after the runner."""
    padding = cfg.eval_batch - len(policies)
    policies, chunks = policies + policies[-1:] * padding, chunks + chunks[-1:] * padding
    params, obs_stats = stacked(policies, (sharding.params, sharding.obs_stats))
    return params, obs_stats, stacked([eval_keys(cfg, chunk) for chunk in chunks], sharding.key)


def stacked(trees: list, shardings: Any) -> Any:
    """Host trees of like structure stacked on a new leading axis, put on the devices as
    `shardings` (the trees' own) with that axis whole."""

    def with_leading_axis(sharding):
        if isinstance(sharding, jax.sharding.NamedSharding):
            spec = jax.sharding.PartitionSpec(None, *sharding.spec)
            return jax.sharding.NamedSharding(sharding.mesh, spec)
        return sharding

    tree = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *trees)
    return put_global(tree, jax.tree_util.tree_map(with_leading_axis, shardings))


def open_run(trainer: Any, resume: bool) -> tuple[Any, Path, dict, list[dict]]:
    """(runner, run dir, config.json's dict, the records so far): fresh runners in a new run
    directory, or with resume the run's checkpoint and its records."""
    cfg = trainer.cfg
    config = run_config(trainer)
    if resume:
        run_dir = Path(cfg.run_dir)
        # init compiles once the file has been read: a missing or damaged one fails at once
        runner, meta = load_run_checkpoint(run_dir, lambda: init_runners(trainer), config["model"])
        if is_main_process():
            write_metrics(run_dir, meta["metrics"])
            record_resume(run_dir, algorithm_module(trainer).__file__)
        return runner, run_dir, config, meta["metrics"]
    runner = init_runners(trainer)
    if not is_main_process():
        return runner, Path(cfg.run_dir), config, []
    name = f"runs/{trainer.model.lower()}-{cfg.task}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    return runner, create_run_dir(cfg.run_dir or name, config), config, []


def header_lines(trainer: Any, config: dict, run_dir: Path, done_chunks: int | None) -> list[str]:
    """What the run is: its model, sizes, batch, chunks, devices and run dir."""
    cfg = trainer.cfg
    chunks = num_chunks(cfg)
    resume = done_chunks is not None
    knots = f" (knots {config['knot_params']:,} of them)" if config["knot_params"] else ""
    return [
        f"{config['model']} ({config['algorithm']}.py) on {trainer.env.name}: hidden "
        f"{trainer.hidden}, policy {config['policy_params']:,} params, value "
        f"{config['value_params']:,} params" + knots,
        f"{cfg.num_seeds} seed(s) x {cfg.num_envs} envs x {cfg.unroll_length} steps per "
        f"batch; {chunks} chunks of {steps_per_chunk(cfg):,} steps = "
        f"{chunks * steps_per_chunk(cfg):,} steps per seed on {jax.device_count()} device(s); "
        f"run dir {run_dir}" + (f"; resuming after chunk {done_chunks}" if resume else ""),
    ]


def compile_programs(trainer: Any, runner: Any, sharding: Any, replicated: Any):
    """(train_chunk, evaluate), jitted for these shardings and compiled ahead of the loop (so
    the first chunk's time is training, not compiling); train_chunk vmapped over the seeds.
    XLA compiles without the GIL, so train_chunk compiles in a thread while this one traces
    and compiles evaluate; both trace here, in one order, for the persistent cache's names."""
    chunks = jax.jit(jax.vmap(trainer.train_chunk), out_shardings=(sharding, replicated))
    lowered = chunks.lower(runner)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        train_chunk = pool.submit(lowered.compile)
        evaluate = compile_evaluate(trainer, runner, sharding, replicated)
        return train_chunk.result(), evaluate


def compile_evaluate(trainer: Any, runner: Any, sharding: Any, replicated: Any) -> Callable:
    """evaluate(runner, *evaluation_inputs(...)), compiled: the evaluations of --eval-batch
    policies and of every seed in one program, each as trainer.evaluate evaluates the runner
    with the policy's params and obs_stats."""

    def evaluate_each(runner, params, obs_stats, keys):
        def evaluate_seeds(params, obs_stats, keys):
            policy = runner._replace(params=params, obs_stats=obs_stats)
            return jax.vmap(trainer.evaluate)(policy, keys)

        return jax.vmap(evaluate_seeds)(params, obs_stats, keys)

    policy = fetch((runner.params, runner.obs_stats))
    inputs = evaluation_inputs(trainer.cfg, [policy], [0], sharding)
    return jax.jit(evaluate_each, out_shardings=replicated).lower(runner, *inputs).compile()


def finish_run(trainer: Any, run: RunLog) -> None:
    """The closing line, the learning curve and (KAN models) seed 0's edges on its last
    evaluation episode."""
    history = run.history

    def mean_return_at(env_steps: int) -> float:  # over the seeds
        return np.mean([r["eval_return_mean"] for r in history if r["env_steps"] == env_steps])

    first = mean_return_at(history[0]["env_steps"])
    last = mean_return_at(history[-1]["env_steps"])
    run.log(
        f"eval return {first:.2f} at step {history[0]['env_steps']:,} -> {last:.2f} at step "
        f"{history[-1]['env_steps']:,}"
        + (" (mean over seeds)" if trainer.cfg.num_seeds > 1 else "")
    )
    if run.writes:
        plot_learning_curve(run.run_dir)
        module = algorithm_module(trainer)
        if hasattr(module, "edge_functions") and run.episode is not None:
            write_edges(
                module,
                trainer,
                seed_slice(run.runner.params),
                seed_slice(run.runner.obs_stats),
                seed_slice(run.episode),
                run.run_dir / "edges.png",
            )
    run.log(f"done in {format_seconds(time.time() - run.start)}; wrote {run.run_dir}")


class RunStopped(Exception):
    """The run stopped early on SIGTERM, with every finished chunk evaluated and checkpointed."""


class StopOnSigterm:
    """While active, SIGTERM (what `timeout`, Slurm and Kubernetes send before they kill) sets
    `requested` instead of killing: the loop then stops after the chunk it is training, so the
    chunks that wait for their --eval-batch are evaluated and checkpointed, not lost. Only in a
    single-process run's main thread: hosts that stopped at different chunks would deadlock in
    their next collective, so with several processes SIGTERM kills as before."""

    def __init__(self):
        self.requested = False
        self.installed = False
        self.previous = None

    def __enter__(self) -> StopOnSigterm:
        if jax.process_count() == 1 and threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGTERM, self.request)
            self.installed = True
        return self

    def request(self, signum: int, frame: Any) -> None:
        self.requested = True

    def __exit__(self, *exc_info) -> None:
        if self.installed:  # None: the handler before was not Python's; the default is closest
            signal.signal(
                signal.SIGTERM, signal.SIG_DFL if self.previous is None else self.previous
            )


def train(trainer: Any, resume: bool = False) -> tuple[Any, Path]:
    """The Python loop between evaluations: train a chunk, evaluate, checkpoint, log. All seeds
    run in one jitted program (vmap). With resume, the run continues from RUN_DIR/checkpoint.npz
    (params, optimiser states, normalisers, env states, rngs, metrics so far) and ends exactly as
    if uninterrupted. A SIGTERM stops it after the chunk it is training (StopOnSigterm). Every
    process computes; process 0 alone writes files and console lines."""
    # The persistent compilation cache keys on the names JAX gives a program's private
    # functions, which count what its in-memory trace caches hold (jax-ml/jax#38828): from empty
    # caches a second run in one process (a test, a notebook) reuses the first's compiled code.
    jax.clear_caches()
    runner, run_dir, config, history = open_run(trainer, resume)
    done_chunks = history[-1]["env_steps"] // steps_per_chunk(trainer.cfg) if history else 0
    if is_main_process():
        print("\n".join(header_lines(trainer, config, run_dir, done_chunks if resume else None)))
    sharding, replicated = seed_sharding(trainer.cfg, runner)
    runner = put_global(runner, sharding)
    start = time.time()
    train_chunk, evaluate = compile_programs(trainer, runner, sharding, replicated)
    run = RunLog(trainer, run_dir, config, history, evaluate, sharding, time.time() - start, start)
    run.log(f"compiled in {run.compile_seconds:.1f}s")
    if not history:  # the untrained policy: every curve and table starts at step 0
        run.record(runner, 0, {}, 0.0)
    with StopOnSigterm() as stop:
        for chunk in range(done_chunks, num_chunks(trainer.cfg)):
            chunk_start = time.time()
            runner, metrics = train_chunk(runner)
            run.record(runner, chunk + 1, fetch(metrics), time.time() - chunk_start)
            if stop.requested and chunk + 1 < num_chunks(trainer.cfg):
                stop_early(run, runner, chunk + 1)
    finish_run(trainer, run)
    return runner, run_dir


def stop_early(run: RunLog, runner: Any, chunks_done: int) -> None:
    """Evaluate the chunks that wait for their batch, checkpoint, and raise RunStopped."""
    if run.pending:
        run.evaluate_pending(runner)
    env_steps = chunks_done * steps_per_chunk(run.cfg)
    raise RunStopped(
        f"SIGTERM: stopped after chunk {chunks_done} of {num_chunks(run.cfg)} (env step "
        f"{env_steps:,}), evaluated and checkpointed; continue with --resume {run.run_dir}"
    )


def run_main(
    config_cls: type,
    make_train: Callable[[Any], Any],
    description: str,
    presets: dict[str, dict],
    argv: list[str] | None = None,
) -> int:
    """An rpo_*.py file's command line: parse, resume or start, train; 0, or 2 with one
    `error:` line for bad input, a refused resume or a non-finite run, or 143 with one
    `stopped:` line after a SIGTERM stopped it early (StopOnSigterm)."""
    cfg, given, resume, distributed = parse_args(config_cls, argv, description, presets)
    try:
        if cfg.run_dir and not resume:  # before the envs are built; with --distributed every
            refuse_existing_run_dir(cfg.run_dir)  # host refuses, not process 0 alone
        if distributed:
            if not (resume or cfg.run_dir):  # a default name holds each host's own clock
                raise ValueError(
                    "--distributed needs --run-dir (or --resume) on a filesystem "
                    "that every host sees"
                )
            init_distributed()
        if resume:  # the saved flags; the checkpoint's model is checked when it is read
            cfg = resume_config(config_cls, Path(resume), given)[0]
        train(make_train(cfg), resume=bool(resume))
    except CLI_ERRORS as err:
        return report_error(err)
    except RunStopped as stopped:
        print(f"stopped: {stopped}", file=sys.stderr)
        return 128 + signal.SIGTERM  # a shell's status for a process that SIGTERM ended
    return 0


# === The learning curve a run draws ==========================================================
# (analyze.py plot draws several runs side by side with the same pieces)


def run_records(run_dir: str | os.PathLike) -> tuple[dict, list[dict]]:
    """(config.json, metrics records) of a run directory; a record without a seed takes its
    run's."""
    config = read_run_config(Path(run_dir))
    return config, [{"seed": config.get("seed"), **r} for r in read_metrics(run_dir)]


def seed_curves(
    records: list[dict], metric: str = "eval_return_mean"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(env_steps, metric) of every seed in one run's metrics records, over the records that
    log it (a training metric: not the evaluation at 0 steps), a per-action metric averaged
    over the actions."""
    by_seed: dict[Any, list[dict]] = {}
    for record in records:
        if metric in record:
            by_seed.setdefault(record.get("seed"), []).append(record)
    return [
        (
            np.array([r["env_steps"] for r in seed], float),
            np.array([np.mean(r[metric]) for r in seed], float),
        )
        for seed in by_seed.values()
    ]


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]]):
    """Mean, min and max over seeds at the env steps that every seed reached."""
    length = min(len(steps) for steps, _ in curves)
    steps = curves[0][0][:length]
    stacked = np.stack([returns[:length] for _, returns in curves])
    return steps, stacked.mean(0), stacked.min(0), stacked.max(0)


def pyplot():
    """matplotlib.pyplot on the Agg backend: pictures are files, no display is needed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_curve(
    ax: Any, model: str, curves: list, records: list[dict] | None, color: str | None = None
) -> None:
    """One model's curve: the mean over its seeds' curves, shaded over their min-max; one
    seed's shaded over its evaluation episodes' min-max from its eval records instead, or not
    shaded without them (a training metric's curve). color: the line's (matplotlib's next by
    default)."""
    steps, mean, low, high = aggregate(curves)
    if len(curves) > 1:
        spread = "seeds"
    elif records is not None:  # the mean where a record has no min/max
        spread = "episodes"
        seen = records[: len(steps)]
        low = np.array([r.get("eval_return_min", r["eval_return_mean"]) for r in seen], float)
        high = np.array([r.get("eval_return_max", r["eval_return_mean"]) for r in seen], float)
    else:
        spread = None
    label = f"{model}: {seeds_text(len(curves))}"
    label += f", min-max over {spread}" if spread else ""
    (line,) = ax.plot(steps / 1e6, mean, label=label, color=color)
    if spread:
        ax.fill_between(steps / 1e6, low, high, color=line.get_color(), alpha=0.2)


LEGEND_INSIDE_MAX = 6  # curves a panel's legend can list inside it without hiding one


def legend_room(curves: int) -> float:
    """The inches a figure grows by so that a panel's legend of `curves` rows fits below it,
    where finish_axes puts a legend of more than LEGEND_INSIDE_MAX; 0 for one inside."""
    return 0.18 * curves if curves > LEGEND_INSIDE_MAX else 0.0


def panel_title(task: str, model: str | None = None, seeds: int = 1) -> str:
    """The task's env name; with one model, "MODEL on TASK, N seeds"."""
    name = HUMANOID_TASKS.get(task, task)
    return name if model is None else f"{model} on {name}, {seeds_text(seeds)}"


def seeds_text(seeds: int) -> str:
    return f"{seeds} seed{'s' * (seeds > 1)}"


def finish_axes(ax: Any, title: str, ylabel: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set(xlabel="environment steps (millions)", ylabel=ylabel)
    ax.grid(alpha=0.3)
    if len(ax.get_lines()) > LEGEND_INSIDE_MAX:  # below the axes, where it hides no curve
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    else:
        ax.legend(fontsize=8)


def plot_learning_curve(run_dir: str | os.PathLike, out: str | os.PathLike | None = None) -> None:
    """RUN_DIR/learning_curve.png (or out): the run's eval return against env steps."""
    config, records = run_records(run_dir)
    curves = seed_curves(records)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4))
    draw_curve(ax, config["model"], curves, records)
    # an rpo file's run (its config names the file) evaluates the mean action, brax_ppo.py's
    # samples the policy unless --deterministic-eval
    policy = "mean" if "algorithm" in config or config.get("deterministic_eval") else "sampled"
    finish_axes(
        ax,
        panel_title(config["task"], config["model"], len(curves)),
        f"eval episode return ({policy} action)",
    )
    fig.tight_layout()
    fig.savefig(out or Path(run_dir) / "learning_curve.png", dpi=120)
    plt.close(fig)


# === The edges picture a KAN run draws: its actor's first-layer edge functions ===============


def seed_slice(tree: Any, seed: int = 0) -> Any:
    """One seed's part of a tree whose leaves carry the seed axis first."""
    return jax.tree_util.tree_map(lambda x: x[seed], tree)


def edge_curves(
    module: Any, actor: dict, stats: ObsStats, obs: jax.Array, cfg: Any, points: int = 200
) -> dict:
    """The actor's first layer over the observations `obs` (T, I) of one episode: what each
    edge saw (inputs (T, I)), phi_io on a grid over that range (grid (points, I), phi
    (points, I, O)), and importance (I, O), the spread (std) of phi_io over the episode,
    pykan's edge score; knots and initial_knots where the layer has them."""
    edges = module.edge_functions(actor["layer0"], normalize_obs(stats, obs), cfg)
    inputs = edges["inputs"]
    low = inputs.min(0)
    high = inputs.max(0)
    pad = jnp.where(high - low > 1e-6, 0.0, 0.5)  # an input that never moved: a unit window
    grid = (low - pad) + (high - low + 2 * pad) * jnp.linspace(0.0, 1.0, points)[:, None]
    curves = {
        "inputs": inputs,
        "grid": grid,
        "phi": edges["phi"](grid),
        "importance": edges["phi"](inputs).std(0),
    }
    curves.update({k: edges[k] for k in ("knots", "initial_knots") if k in edges})
    return jax.device_get(curves)


def edge_knots(curves: dict, name: str, i: int, o: int) -> np.ndarray | None:
    """The knots of edge (i, o): shared (I, K) or per output (I, O, K); None if none."""
    knots = curves.get(name)
    if knots is None:
        return None
    return knots[i] if knots.ndim == 2 else knots[i, o]


def plot_edges(curves: dict, out: str | os.PathLike, title: str, top: int = 16) -> None:
    """The `top` most important edges, each its phi over the observed inputs with their
    histogram beneath and the knots marked (dashed: where learnable knots started), and
    the importance of every (observation, hidden unit) edge as a heat map."""
    plt = pyplot()
    importance = curves["importance"]
    order = np.argsort(importance, axis=None)[::-1][:top]
    cols = min(4, len(order))
    rows = -(-len(order) // cols)
    fig = plt.figure(figsize=(3 * cols + 6, 2.4 * rows + 0.6), layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[3 * cols, 6])
    axes = left.subplots(rows, cols, squeeze=False).ravel()
    for ax, flat in zip(axes, order, strict=False):  # the grid may have spare axes
        i, o = np.unravel_index(flat, importance.shape)
        ax.plot(curves["grid"][:, i], curves["phi"][:, i, o], color="C0")
        hist = ax.twinx()
        hist.hist(curves["inputs"][:, i], bins=30, color="0.6", alpha=0.5)
        hist.set(ylim=(0, hist.get_ylim()[1] * 4), yticks=[])  # it fills the lowest quarter
        knots, initial = (edge_knots(curves, name, i, o) for name in ("knots", "initial_knots"))
        moved = initial is not None and not np.allclose(knots, initial)
        for marks, style in ((knots, "--"), (initial if moved else None, ":")):
            for t in [] if marks is None else marks:
                ax.axvline(t, color="C3", ls=style, lw=0.8, alpha=0.7)
        ax.set_title(f"obs {i} -> hidden {o} (spread {importance[i, o]:.3f})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlim(curves["grid"][0, i], curves["grid"][-1, i])
    for ax in axes[len(order) :]:
        ax.axis("off")
    for ax in axes[len(order) - cols : len(order)]:
        ax.set_xlabel("edge input u (normalised obs, after any LayerNorm)", fontsize=7)
    left.suptitle(
        f"{title}: top {len(order)} edges of the actor's first layer, phi(u) over one "
        "evaluation episode (grey: inputs; red: knots, dotted: initial)",
        fontsize=9,
    )
    ax = right.subplots()
    image = ax.imshow(importance.T, aspect="auto", cmap="viridis", interpolation="nearest")
    ax.set(xlabel="observation index", ylabel="hidden unit")
    ax.set_title("edge importance (std of phi over the episode)", fontsize=9)
    right.colorbar(image, ax=ax)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def write_edges(
    module: Any,
    trainer: Any,
    params: dict,
    stats: ObsStats,
    episode: dict,
    out: str | os.PathLike,
    top: int = 16,
) -> None:
    """edges.png of one seed's actor on one recorded evaluation episode."""
    obs = episode["obs"][: max(int(episode["length"]), 1)]
    curves = edge_curves(module, params["actor"], stats, obs, trainer.cfg)
    plot_edges(curves, out, f"{trainer.model} on {trainer.env.name}", top)
