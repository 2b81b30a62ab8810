"""MuJoCo Playground's own Brax PPO (its DM Control config) on a humanoid: the MLP reference.

    python brax_ppo.py --task walk --run-dir results/brax_ppo-walk

Writes config.json and metrics.jsonl in the rpo_*.py format, so `python analyze.py plot` draws
it beside the KAN runs, and bench.py times it. A reference only: the rpo_*.py files do not use
brax. Brax PPO cannot resume, so a run must fit in one sitting.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

import common

MODEL = "Brax-PPO"


def playground_config(task: str):
    """Playground's brax_ppo_config for this DM Control env with MJX impl='jax'."""
    from mujoco_playground.config import dm_control_suite_params

    return dm_control_suite_params.brax_ppo_config(common.resolve_task(task), "jax")


def scale_envs(config, num_envs: int):
    """Playground's config at num_envs training envs: batch_size scales with them (Brax needs
    batch_size x num_minibatches to be a multiple of num_envs), every other setting stays."""
    batch_size = config.batch_size * num_envs / config.num_envs
    if num_envs <= 0 or batch_size != int(batch_size) or batch_size < 1:
        raise ValueError(
            f"--num-envs {num_envs} does not scale Playground's batch_size "
            f"{config.batch_size} at {config.num_envs} envs to a whole number"
        )
    config.batch_size = int(batch_size)
    config.num_envs = num_envs
    return config


def steps_per_update(config) -> int:
    return config.batch_size * config.unroll_length * config.num_minibatches


def eval_interval(config, total_steps: int, eval_every: int) -> int:
    """The env steps between Brax PPO's evaluations nearest eval_every: Brax trains
    max(num_resets_per_eval, 1) blocks of whole updates between two evals and runs every eval
    interval to the end, so total_steps must be a whole number of intervals or it overshoots."""
    block = steps_per_update(config) * max(config.num_resets_per_eval, 1)
    interval = max(1, round(eval_every / block)) * block
    if total_steps <= 0 or total_steps % interval:
        suggestion = max(1, round(total_steps / interval)) * interval
        raise ValueError(
            f"Brax PPO at {config.num_envs} envs evaluates every multiple of {block:,} env steps "
            f"({steps_per_update(config):,} per update x {max(config.num_resets_per_eval, 1)} "
            f"resets); --total-steps {total_steps:,} is not a whole number of its "
            f"{interval:,}-step eval intervals (e.g. {suggestion:,}, or a smaller --eval-every)"
        )
    return interval


def training_sps(metrics: dict, config) -> float:
    """Env steps per training second of the last training epoch. Brax's training/sps divides
    the steps of all num_resets_per_eval epochs by the time of one, so it is that many times
    too high."""
    return float(metrics.get("training/sps", 0.0)) / max(config.num_resets_per_eval, 1)


def run(task: str, config, progress_fn, seed: int = 0):
    """Train Brax PPO with `config`; progress_fn(env_steps, metrics) at every evaluation."""
    if not hasattr(jax, "device_put_replicated"):  # removed in JAX 0.10; brax 0.14.2 calls it
        jax.device_put_replicated = lambda tree, devices: jax.tree_util.tree_map(
            lambda x: jnp.stack([x] * len(devices)), tree
        )
    from brax.training.agents.ppo import train as ppo
    from mujoco_playground import registry, wrapper

    env = registry.load(common.resolve_task(task), config_overrides={"impl": "jax"})
    kwargs = {k: v for k, v in config.items() if k != "network_factory"}
    return ppo.train(
        environment=env,
        wrap_env_fn=wrapper.wrap_for_brax_training,
        progress_fn=progress_fn,
        seed=seed,
        **kwargs,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--task", default="walk", help="stand, walk, run or a DM Control name")
    # Brax evaluates after 10 updates (num_resets_per_eval) of 983,040 steps at 2048 envs:
    # three such intervals are the largest budget within the paper's 32M
    parser.add_argument(
        "--total-steps",
        type=int,
        default=29_491_200,
        help="env steps; a whole number of eval intervals (Brax overshoots others)",
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=9_830_400,
        help="env steps between evaluations (rounded to Brax's blocks of updates)",
    )
    parser.add_argument(
        "--num-envs",
        type=int,
        default=None,
        help="training envs (default Playground's 2048); batch_size scales with them",
    )
    parser.add_argument(
        "--num-eval-envs",
        type=int,
        default=128,
        help="evaluation episodes per eval (Brax's default 128)",
    )
    parser.add_argument(
        "--deterministic-eval",
        action="store_true",
        help="evaluate the mean action, as the rpo_*.py files do (Brax's and "
        "Playground's default samples the policy)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--run-dir", default=None, help="default runs/brax_ppo-<task>-s<seed>-<time>"
    )
    args = parser.parse_args(argv)
    try:
        config = playground_config(args.task)
        if args.num_envs is not None:
            config = scale_envs(config, args.num_envs)
        config.num_timesteps = args.total_steps
        config.num_eval_envs = args.num_eval_envs
        config.deterministic_eval = args.deterministic_eval
        config.num_evals = (
            args.total_steps // eval_interval(config, args.total_steps, args.eval_every) + 1
        )
        run_dir = common.create_run_dir(
            args.run_dir
            or f"runs/brax_ppo-{args.task}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}",
            {
                "model": MODEL,
                "task": args.task,
                "seed": args.seed,
                **config.to_dict(),
                "provenance": common.provenance(__file__),
            },
        )
    except (ValueError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    start = time.time()
    progress = common.Progress(args.total_steps)

    def log(env_steps, metrics):
        record = {
            "seed": args.seed,
            "env_steps": int(env_steps),
            "wall_time": time.time() - start,
            "sps": training_sps(metrics, config),
            "eval_return_mean": float(metrics["eval/episode_reward"]),
            "eval_return_std": float(metrics.get("eval/episode_reward_std", 0.0)),
            "device": jax.devices()[0].device_kind,
        }
        common.append_metrics(run_dir, record)
        print(progress.line(int(env_steps), [record]), flush=True)

    print(
        f"{MODEL} on {common.resolve_task(args.task)}: {config.num_envs} envs, "
        f"{args.total_steps:,} steps, run dir {run_dir}"
    )
    run(args.task, config, log, args.seed)
    common.plot_learning_curve(run_dir)
    print(f"done in {common.format_seconds(time.time() - start)}; wrote {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
