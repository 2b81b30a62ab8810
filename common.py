"""Helpers shared by rpo_trukan.py, rpo_kan.py and rpo_sinekan.py.

Only what all three algorithm files need and none of them defines: the vectorised MuJoCo
Playground env with auto-reset and termination/truncation flags, a jitted evaluator, run
directories and logging, atomic checkpoints, and the Figure-2-style plot.

    python common.py plot runs/a runs/b -o fig.png
    python common.py table runs/a runs/b
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# ---------------------------------------------------------------------------------------------
# Env
# ---------------------------------------------------------------------------------------------

HUMANOID_TASKS = {"stand": "HumanoidStand", "walk": "HumanoidWalk", "run": "HumanoidRun"}
EPISODE_LENGTH = 1000


def dm_control_names() -> tuple[str, ...]:
    from mujoco_playground import registry

    return tuple(registry.dm_control_suite.ALL_ENVS)


def resolve_task(task: str) -> str:
    """Map `stand`/`walk`/`run` or any playground DM Control Suite name to its env name."""
    if task in HUMANOID_TASKS:
        return HUMANOID_TASKS[task]
    names = dm_control_names()
    if task in names:
        return task
    valid = ", ".join(list(HUMANOID_TASKS) + list(names))
    raise ValueError(f"unknown task {task!r}; valid tasks: {valid}")


class EnvState(NamedTuple):
    inner: Any  # the playground State of every env, leading axis N
    t: jax.Array  # (N,) steps taken in the current episode
    episode_return: jax.Array  # (N,) return of the current episode so far
    key: jax.Array  # for the fresh resets of finished episodes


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

    Playground's DM Control envs never terminate except on NaN physics, so every episode
    normally ends by truncation at `episode_length` steps. Finished envs restart from a
    fresh `env.reset` with a new key; the reset is computed only on steps where some env
    finished (a `lax.cond`), which under a vmap over seeds becomes a select.
    """

    name: str
    env: Any
    num_envs: int
    episode_length: int = EPISODE_LENGTH

    @property
    def obs_size(self) -> int:
        return int(self.env.observation_size)

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def reset(self, key: jax.Array, stagger: bool = False) -> tuple[EnvState, jax.Array]:
        """Reset every env. With stagger, each env's first time limit comes after a random
        number of steps, so envs are spread over the episode instead of in lockstep."""
        key, reset_key, stagger_key = jax.random.split(key, 3)
        with _physics_precision():
            inner = jax.vmap(self.env.reset)(jax.random.split(reset_key, self.num_envs))
        t = jnp.zeros(self.num_envs, jnp.int32)
        if stagger:
            t = jax.random.randint(stagger_key, (self.num_envs,), 0, self.episode_length)
        state = EnvState(inner, t, jnp.zeros(self.num_envs), key)
        return state, _finite(inner.obs)

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        with _physics_precision():
            inner = jax.vmap(self.env.step)(state.inner, action)
        reward, terminated = _reward_and_termination(inner)
        final_obs = _finite(inner.obs)
        t = state.t + 1
        truncated = (t >= self.episode_length) & ~terminated
        done = terminated | truncated
        episode_return = state.episode_return + reward

        key, reset_key = jax.random.split(state.key)
        inner = jax.lax.cond(
            jnp.any(done),
            lambda: _where_tree(done, self._fresh_reset(reset_key), inner),
            lambda: inner,
        )
        new_state = EnvState(
            inner=inner,
            t=jnp.where(done, 0, t),
            episode_return=jnp.where(done, 0.0, episode_return),
            key=key,
        )
        result = StepResult(
            obs=_finite(inner.obs),
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=final_obs,
            episode_return=jnp.where(done, episode_return, 0.0),
            episode_length=jnp.where(done, t, 0),
        )
        return new_state, result

    def _fresh_reset(self, key: jax.Array) -> Any:
        with _physics_precision():
            return jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))


def make_env(task: str, num_envs: int, impl: str = "jax",
             episode_length: int = EPISODE_LENGTH) -> VecEnv:
    """The vectorised env for `task` (stand/walk/run or any playground DM Control name).

    impl='jax' is pure MJX (the paper's); impl='warp' needs warp-lang and a GPU.
    """
    from mujoco_playground import registry

    if num_envs <= 0:
        raise ValueError(f"num_envs must be positive, got {num_envs}")
    name = resolve_task(task)
    env = registry.load(name, config_overrides={"impl": impl})
    if jax.process_count() > 1:
        # mjx.put_model puts the model on jax.devices()[0], which on every process but 0 is
        # another host's device (--distributed): put it on this host's own device instead.
        from mujoco import mjx

        env._mjx_model = mjx.put_model(env.mj_model, impl=impl, device=jax.local_devices()[0])
    return VecEnv(name=name, env=env, num_envs=num_envs, episode_length=episode_length)


def _physics_precision():
    # TF32 matmuls on Ampere/Hopper destabilise MJX humanoids (mujoco_playground issue #86).
    return jax.default_matmul_precision("highest")


def _finite(x: jax.Array) -> jax.Array:
    # NaN physics must not reach the networks: the step is flagged terminated instead.
    return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def _reward_and_termination(inner: Any) -> tuple[jax.Array, jax.Array]:
    # A NaN reward (NaN physics, mujoco_playground #240) must not reach the critic: it is
    # zeroed and the episode ends there, as it does when the env flags NaN physics as done.
    finite = jnp.isfinite(inner.reward)
    return jnp.where(finite, inner.reward, 0.0), (inner.done > 0) | ~finite


def _where_tree(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(select, on_true, on_false)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------

PolicyFn = Callable[[Any, jax.Array, jax.Array], jax.Array]  # (params, obs, key) -> action


def make_evaluator(env: VecEnv, policy_fn: PolicyFn) -> Callable[[Any, jax.Array], dict]:
    """A jitted `evaluate(params, key)` running one episode in each of env.num_envs envs.

    Each episode runs until it terminates or reaches env.episode_length steps; the result
    holds mean/std/min/max episode return and mean episode length.
    """

    def evaluate(params: Any, key: jax.Array) -> dict:
        key, reset_key = jax.random.split(key)
        with _physics_precision():
            inner = jax.vmap(env.env.reset)(jax.random.split(reset_key, env.num_envs))
        alive = jnp.ones(env.num_envs, bool)
        totals = jnp.zeros(env.num_envs)
        lengths = jnp.zeros(env.num_envs, jnp.int32)

        def step(carry, step_key):
            inner, alive, totals, lengths = carry
            action = policy_fn(params, _finite(inner.obs), step_key)
            with _physics_precision():
                inner = jax.vmap(env.env.step)(inner, action)
            reward, terminated = _reward_and_termination(inner)
            totals = totals + jnp.where(alive, reward, 0.0)
            lengths = lengths + alive
            alive = alive & ~terminated
            return (inner, alive, totals, lengths), None

        step_keys = jax.random.split(key, env.episode_length)
        (_, _, totals, lengths), _ = jax.lax.scan(step, (inner, alive, totals, lengths),
                                                  step_keys)
        return {
            "eval_return_mean": totals.mean(),
            "eval_return_std": totals.std(),
            "eval_return_min": totals.min(),
            "eval_return_max": totals.max(),
            "eval_length_mean": lengths.mean(),
        }

    return jax.jit(evaluate)


# ---------------------------------------------------------------------------------------------
# Run directories and logging
# ---------------------------------------------------------------------------------------------


def refuse_existing_run_dir(run_dir: str | os.PathLike) -> None:
    """FileExistsError if `run_dir` exists and holds anything."""
    path = Path(run_dir)
    if path.exists() and any(path.iterdir()):
        raise FileExistsError(f"run directory {path} already exists; choose another --run-dir"
                              " or pass --resume to continue it")


def create_run_dir(run_dir: str | os.PathLike, config: dict) -> Path:
    """Make a new run directory and write config.json; refuse to reuse an existing one."""
    refuse_existing_run_dir(run_dir)
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return path


def append_metrics(run_dir: str | os.PathLike, record: dict) -> None:
    """Append one JSON object (numbers made plain floats) to RUN_DIR/metrics.jsonl."""
    with open(Path(run_dir) / "metrics.jsonl", "a") as f:
        f.write(_metrics_line(record))


def write_metrics(run_dir: str | os.PathLike, records: list[dict]) -> None:
    """Replace RUN_DIR/metrics.jsonl with these records, atomically (used on resume)."""
    path = Path(run_dir) / "metrics.jsonl"
    lines = "".join(_metrics_line(r) for r in records)
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text(lines)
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
    if array.ndim == 0:
        return array.item()
    return array.tolist()


class Progress:
    """Console lines with percent done, env steps, steps/s, ETA and eval return."""

    def __init__(self, total_steps: int, start_step: int = 0):
        self.total_steps = total_steps
        self.start_step = start_step
        self.start_time = time.time()

    def line(self, env_steps: int, eval_mean: float, eval_std: float) -> str:
        sps = self.sps(env_steps)
        # no steps yet (Brax PPO's first eval comes before any training): no rate, no ETA
        eta = format_seconds((self.total_steps - env_steps) / sps) if sps > 0 else "?"
        pct = 100.0 * env_steps / self.total_steps
        return (f"[{pct:5.1f}%] steps {env_steps:>12,} | {sps:>9,.0f} SPS | "
                f"ETA {eta} | eval return {eval_mean:8.2f} ± {eval_std:.2f}")

    def sps(self, env_steps: int) -> float:
        return (env_steps - self.start_step) / max(time.time() - self.start_time, 1e-9)


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


# ---------------------------------------------------------------------------------------------
# Several hosts
# ---------------------------------------------------------------------------------------------


def init_distributed() -> None:
    """Join a multi-host run: `jax.distributed.initialize()` (the --distributed flag).

    On SLURM, Open MPI, Kubernetes or Cloud TPU the cluster is detected; by hand, set
    JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID
    on every host. CPU processes talk through gloo (the tests run two on one machine).
    """
    count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(num_processes=int(count) if count else None,
                               process_id=int(index) if index else None)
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


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------


class CheckpointError(Exception):
    """A checkpoint file is missing, damaged or does not match what the caller expects."""


# The mjx.Data fields that the next mjx.step reads (MuJoCo's integration state, the controls
# and applied forces, and the constraint solver's warm start). The step's forward pass
# recomputes every other field (kinematics, inertia, contacts, constraint Jacobians: 97% of a
# humanoid's 30.5 kB of mjx.Data per env) before using it, so checkpoints leave them out.
MJX_STATE_FIELDS = ("time", "qpos", "qvel", "act", "history", "plugin_state", "qacc_warmstart",
                    "ctrl", "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos",
                    "mocap_quat", "userdata")


def _is_mjx_data(x: Any) -> bool:
    from mujoco import mjx

    return isinstance(x, mjx.Data)


def resume_state(tree: Any) -> Any:
    """`tree` with every mjx.Data cut down to a dict of its MJX_STATE_FIELDS."""
    return jax.tree_util.tree_map(
        lambda x: {f: getattr(x, f) for f in MJX_STATE_FIELDS} if _is_mjx_data(x) else x,
        tree, is_leaf=_is_mjx_data)


def with_resume_state(like: Any, state: Any) -> Any:
    """`like` with the values of `state` (a resume_state tree) put in; the fields that the
    next step recomputes keep like's values."""
    return jax.tree_util.tree_map(lambda x, s: x.replace(**s) if _is_mjx_data(x) else s,
                                  like, state, is_leaf=_is_mjx_data)


def save_checkpoint(path: str | os.PathLike, tree: Any, meta: dict) -> None:
    """Write a pytree of arrays plus a JSON-able dict to one .npz file, atomically.

    MuJoCo states in the tree are written as their resume_state. The data go to a temporary
    file in the same directory, are flushed to disk, and the file is renamed over `path`, so
    a kill at any moment leaves the previous file intact.
    """
    path = Path(path)
    tree = resume_state(tree)
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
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
    """Read a checkpoint into the structure of `like`; returns (tree, meta).

    MuJoCo states get the saved fields and like's values for the rest (see resume_state).
    Raises CheckpointError naming the file when it is missing, truncated or corrupt, or
    when its leaves do not match `like` in names, shapes or dtypes.
    """
    path = Path(path)
    full, like = like, resume_state(like)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["__header__"]).decode())
            stored = [data[f"leaf{i}"] for i in range(len(header["leaf_names"]))]
    except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({err})") from err

    expected, treedef = jax.tree_util.tree_flatten_with_path(like)
    names = [jax.tree_util.keystr(key_path) for key_path, _ in expected]
    if names != header["leaf_names"]:
        raise CheckpointError(f"checkpoint {path} holds a different tree than expected "
                              f"({len(header['leaf_names'])} leaves, expected {len(names)})")
    for name, (_, want), got in zip(names, expected, stored):
        want = np.asarray(want)
        if want.shape != got.shape or want.dtype != got.dtype:
            raise CheckpointError(f"checkpoint {path}: leaf {name} is {got.dtype}{list(got.shape)},"
                                  f" expected {want.dtype}{list(want.shape)}")
    tree = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in stored])
    return with_resume_state(full, tree), header["meta"]


# ---------------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------------


def load_runs(run_dirs: list[str]) -> dict[tuple[str, str], list[list[dict]]]:
    """{(task, model): [the metrics records of each run]} from run directories; a record
    without a seed takes its run's."""
    runs: dict[tuple[str, str], list[list[dict]]] = {}
    for run_dir in run_dirs:
        config = json.loads((Path(run_dir) / "config.json").read_text())
        records = [{"seed": config.get("seed"), **r} for r in read_metrics(run_dir)]
        runs.setdefault((config.get("task", "?"), config.get("model", "?")), []).append(records)
    return runs


def seed_curves(runs: dict[tuple[str, str], list[list[dict]]]
                ) -> dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]]:
    """{(task, model): [(env_steps, eval_return_mean) per run and seed]} from load_runs."""
    curves: dict[tuple[str, str], list] = {}
    for key, runs_of_key in runs.items():
        for run in runs_of_key:
            by_seed: dict[Any, list[dict]] = {}
            for record in run:
                by_seed.setdefault(record["seed"], []).append(record)
            for records in by_seed.values():
                steps = np.array([r["env_steps"] for r in records], float)
                returns = np.array([r["eval_return_mean"] for r in records], float)
                curves.setdefault(key, []).append((steps, returns))
    return curves


def load_curves(run_dirs: list[str]) -> dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]]:
    """{(task, model): [(env_steps, eval_return_mean) per run and seed]} from run directories."""
    return seed_curves(load_runs(run_dirs))


def aggregate(curves: list[tuple[np.ndarray, np.ndarray]]):
    """Mean, min and max over seeds at the env steps that every seed reached."""
    length = min(len(steps) for steps, _ in curves)
    steps = curves[0][0][:length]
    stacked = np.stack([returns[:length] for _, returns in curves])
    return steps, stacked.mean(0), stacked.min(0), stacked.max(0)


def plot_runs(run_dirs: list[str], out: str | os.PathLike) -> None:
    """One panel per task, one curve per model: mean over seeds with min-max shading."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = load_curves(run_dirs)
    tasks = sorted({task for task, _ in curves}, key=_task_order)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for (curve_task, model), runs in sorted(curves.items()):
            if curve_task != task:
                continue
            steps, mean, low, high = aggregate(runs)
            line, = ax.plot(steps / 1e6, mean, label=f"{model} ({len(runs)} seeds)")
            ax.fill_between(steps / 1e6, low, high, color=line.get_color(), alpha=0.2)
        ax.set_title(HUMANOID_TASKS.get(task, task))
        ax.set_xlabel("environment steps (millions)")
        ax.set_ylabel("eval episode return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


PAPER_MODELS = ("TruKAN-Fixed", "TruKAN-Learnable", "KAN", "SineKAN")


def results_table(run_dirs: list[str], paper_grid: bool = False) -> str:
    """Markdown table per task and model: return at the last eval (mean over seeds), peak of
    the seed-mean curve, seeds, steps reached (at which every seed has an eval) and the cards
    that ran it. With paper_grid, the paper's cells that have no run say "not run yet"."""
    lines = ["| task | model | last eval return | peak return | seeds | steps reached | card |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    runs = load_runs(run_dirs)
    curves = seed_curves(runs)
    cells = set(curves)
    if paper_grid:
        cells |= {(task, model) for task in HUMANOID_TASKS for model in PAPER_MODELS}
        cells.add(("walk", "Brax-PPO"))  # brax_ppo.py: the MLP reference on HumanoidWalk
    for task, model in sorted(cells, key=lambda k: (_task_order(k[0]), k[1])):
        name = HUMANOID_TASKS.get(task, task)
        if (task, model) not in curves:
            lines.append(f"| {name} | {model} |{' not run yet |' * 5}")
            continue
        steps, mean, low, high = aggregate(curves[(task, model)])
        spread = f" ({low[-1]:.1f} - {high[-1]:.1f})" if len(curves[(task, model)]) > 1 else ""
        lines.append(f"| {name} | {model} | {mean[-1]:.1f}{spread} | {mean.max():.1f} | "
                     f"{len(curves[(task, model)])} | {steps[-1] / 1e6:.1f}M | "
                     f"{run_cards(runs[(task, model)]) or 'not recorded'} |")
    return "\n".join(lines)


def run_cards(runs_of_key: list[list[dict]]) -> str:
    """The devices named in these runs' metrics records, joined (older runs name none)."""
    return " + ".join(sorted({r["device"] for run in runs_of_key for r in run if "device" in r}))


def _task_order(task: str):
    order = list(HUMANOID_TASKS)
    return (order.index(task) if task in order else len(order), task)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    plot = commands.add_parser("plot", help="eval return vs env steps from run directories")
    plot.add_argument("run_dirs", nargs="+", help="run directories with config.json and metrics.jsonl")
    plot.add_argument("-o", "--out", default="fig.png", help="output PNG (default fig.png)")
    table = commands.add_parser("table", help="markdown table of last and peak eval return")
    table.add_argument("run_dirs", nargs="*", help="run directories with config.json and metrics.jsonl")
    table.add_argument("--paper-grid", action="store_true",
                       help="also list the paper's tasks x models that have no run (not run yet)")
    args = parser.parse_args(argv)
    try:
        if args.command == "table":
            if not (args.run_dirs or args.paper_grid):
                parser.error("table needs run directories (or --paper-grid)")
            print(results_table(args.run_dirs, args.paper_grid))
            return 0
        plot_runs(args.run_dirs, args.out)
    except (FileNotFoundError, KeyError, json.JSONDecodeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
