"""Why SineKAN learns PointMass slowly (docs/tuning.md, SineKAN's PointMass): two probes.

    python scripts/pointmass_probe.py fit          how fast each actor fits a feedback law
    python scripts/pointmass_probe.py starts RUN_DIR ...   a trained run's policy from 256 starts

fit: each model's actor as `--preset tuned` initialises it (SineKAN also with the settings
the ablation tried), trained by its own file's AdamW at tuned's learning rate, by regression,
no RL, to PointMass's linear feedback toward the target: mean action clip(-0.8 position - 0.4
velocity, -1, 1) in normalised observations (positions U(-2, 2), velocities N(0, 1), batches
of 256). Printed: the mean squared error on 4,096 held-out observations after 0 to 1,000
steps (the tuned grid's PointMass cell takes 5,120).

starts: each seed of a finished PointMass run (its checkpoint), its mean action from 256
fresh starts (the same starts for every seed and run): the mean return, the share of starts
whose episode returns more than 100, and the mean distance to the target (the origin) at the
start of those and of the others.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import analyze  # noqa: E402
import common  # noqa: E402
import rpo_kan  # noqa: E402
import rpo_mlp  # noqa: E402
import rpo_sinekan  # noqa: E402
import rpo_trukan  # noqa: E402

MODELS = (
    (rpo_mlp, []),
    (rpo_trukan, []),
    (rpo_kan, []),
    (rpo_sinekan, []),
    (rpo_sinekan, ["--freq-init", "reference"]),
    (rpo_sinekan, ["--freq-init", "g"]),
    (rpo_sinekan, ["--freq-init", "reference", "--amplitude-init", "fan-out"]),
    (rpo_sinekan, ["--freq-init", "reference", "--layer-norm"]),
)
REPORT_AT = (0, 100, 250, 500, 1000)


def feedback_obs(key: jax.Array, n: int) -> jax.Array:
    """n normalised PointMass observations: positions (2) U(-2, 2), velocities (2) N(0, 1)."""
    position_key, velocity_key = jax.random.split(key)
    return jnp.concatenate(
        [
            jax.random.uniform(position_key, (n, 2), minval=-2.0, maxval=2.0),
            jax.random.normal(velocity_key, (n, 2)),
        ],
        axis=1,
    )


def feedback_action(obs: jax.Array) -> jax.Array:
    return jnp.clip(-0.8 * obs[:, :2] - 0.4 * obs[:, 2:], -1.0, 1.0)


def fit_row(module, flags: list[str]) -> str:
    """The table row of one actor: its errors at REPORT_AT steps of regression."""
    argv = ["--task", "PointMass", "--preset", "tuned", *flags]
    cfg = common.parse_args(module.Config, argv, "", module.PRESETS)[0].resolved()
    hidden = module.choose_hidden(4, 2, cfg)
    actor = module.init_network(jax.random.PRNGKey(0), 4, 4, hidden, cfg)  # mean and std of 2
    learning_rates, decay_mask = module.param_groups(actor, cfg)

    def error(params, obs):
        mean, _ = module.policy_mean_std(params, obs, cfg)
        return ((module.to_action(mean, cfg) - feedback_action(obs)) ** 2).mean()

    @jax.jit
    def step(params, state, key):
        grads = jax.grad(error)(params, feedback_obs(key, 256))
        return module.adamw_update(grads, state, params, learning_rates, decay_mask, cfg)

    held_out, state, errors = (
        feedback_obs(jax.random.PRNGKey(99), 4096),
        module.adamw_init(actor),
        [],
    )
    for i in range(REPORT_AT[-1] + 1):
        if i in REPORT_AT:
            errors.append(f"{float(error(actor, held_out)):.4f}")
        actor, state = step(actor, state, jax.random.PRNGKey(i))
    name = " ".join([module.model_name(cfg), *flags])
    return f"| {name} | {hidden} | " + " | ".join(errors) + " |"


def fit() -> None:
    print(
        "| actor at `--preset tuned` | hidden | "
        + " | ".join(f"{n} steps" for n in REPORT_AT)
        + " |\n|"
        + " --- |" * (len(REPORT_AT) + 2)
    )
    for module, flags in MODELS:
        print(fit_row(module, flags), flush=True)


def starts_rows(run_dir: str, num_starts: int = 256) -> list[str]:
    """One row per seed of a trained PointMass run: its deterministic policy from num_starts."""
    trainer, runner, _ = analyze.load_trained(run_dir)
    module, cfg = common.algorithm_module(trainer), trainer.cfg
    env = common.make_env(cfg.task, num_starts)

    @jax.jit
    def episodes(actor, stats):
        inner = env.fresh_states(jax.random.PRNGKey(7), num_starts)

        def step(carry, _):
            inner, total = carry
            mean, _ = module.policy_mean_std(actor, common.normalize_obs(stats, inner.obs), cfg)
            inner, reward, _ = env.physics_step(inner, module.to_action(mean, cfg))
            return (inner, total + reward), None

        start = jnp.linalg.norm(inner.data.qpos[:, :2], axis=1)
        (_, total), _ = jax.lax.scan(step, (inner, jnp.zeros(num_starts)), None, env.episode_length)
        return start, total

    def mean_of(x):
        return f"{x.mean():.3f}" if x.size else "-"

    rows = []
    for seed in range(cfg.num_seeds):
        start, total = jax.device_get(
            episodes(
                common.seed_slice(runner.params, seed)["actor"],
                common.seed_slice(runner.obs_stats, seed),
            )
        )
        reached = total > 100
        rows.append(
            f"| {trainer.model}, {run_dir} | {cfg.seed + seed} | {total.mean():.1f} | "
            f"{reached.mean():.2f} | {mean_of(start[reached])} | {mean_of(start[~reached])} |"
        )
    return rows


def starts(run_dirs: list[str]) -> None:
    print(
        "| run | seed | mean return | starts above 100 | their start distance | the others' |\n"
        "| --- | --- | --- | --- | --- | --- |"
    )
    for run_dir in run_dirs:
        print("\n".join(starts_rows(run_dir)), flush=True)


if __name__ == "__main__":
    command, args = (sys.argv[1:2] or ["fit"])[0], sys.argv[2:]
    if command == "fit" and not args:
        fit()
    elif command == "starts" and args:
        try:
            starts(args)
        except common.CLI_ERRORS as err:  # not a run directory, or no checkpoint in it
            raise SystemExit(common.report_error(err)) from err
    else:
        print("error: usage: pointmass_probe.py fit | starts RUN_DIR ...", file=sys.stderr)
        raise SystemExit(2)
