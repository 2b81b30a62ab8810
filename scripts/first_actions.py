"""What each model's actor does before any training (docs/tuning.md, SineKAN's first actions).

    python scripts/first_actions.py [TASK ...]      (default: PointMass CartpoleSwingup)

For each model at `--preset tuned` (SineKAN also with the SineKAN code's amplitudes, with
its whole init: --head-scale 1, and with --freq-init g; TruKAN also with the TruKAN code's
init), three seeds initialised as a 3-seed run initialises them: each seed's mean action on
the first observations of 64 envs (averaged over the envs), and how much the mean action and
the actor's last hidden layer vary over 1,024 standard-normal inputs, the scale of normalised
observations (std over the inputs, averaged over the units and seeds): how much the
untrained network sees of its input.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import common  # noqa: E402
import rpo_kan  # noqa: E402
import rpo_mlp  # noqa: E402
import rpo_sinekan  # noqa: E402
import rpo_trukan  # noqa: E402

FAN_OUT = ["--amplitude-init", "fan-out"]  # the SineKAN code's amplitudes
TRUKAN_REFERENCE = ["--coef-init", "reference", "--head-scale", "1"]  # tuned-reference-init
MODELS = (
    (rpo_sinekan, ["--head-scale", "1", *FAN_OUT]),
    (rpo_sinekan, FAN_OUT),
    (rpo_sinekan, []),
    (rpo_sinekan, ["--freq-init", "g"]),
    (rpo_kan, []),
    (rpo_trukan, TRUKAN_REFERENCE),
    (rpo_trukan, []),
    (rpo_mlp, []),
)


def last_hidden(module, actor: dict, x: jax.Array, cfg) -> jax.Array:
    """The actor's second hidden layer (the output layer's input) for inputs x: the MLP's own
    forward pass with an identity output layer, or the KAN files' first two apply_layer."""
    if module is rpo_mlp:
        width = actor["layer2"]["weight"].shape[0]
        identity = {"weight": jnp.eye(width), "bias": jnp.zeros(width)}
        return rpo_mlp.apply_network({**actor, "layer2": identity}, x, cfg)
    for i in range(2):
        x = module.apply_layer(actor[f"layer{i}"], x, cfg)
    return x


def describe(module, flags: list[str], task: str) -> str:
    argv = [
        "--task",
        task,
        "--preset",
        "tuned",
        "--num-seeds",
        "3",
        "--num-envs",
        "64",
        "--num-eval-envs",
        "2",
        *flags,
    ]
    cfg = common.parse_args(module.Config, argv, "", module.PRESETS)[0]
    trainer = module.make_train(cfg)
    runner = jax.device_get(common.init_runners(trainer))
    means, mean_spread, hidden_spread = [], [], []
    for seed in range(cfg.num_seeds):
        actor = common.seed_slice(runner.params["actor"], seed)
        stats = common.seed_slice(runner.obs_stats, seed)
        obs = common.normalize_obs(stats, runner.obs[seed])
        means.append(np.asarray(module.policy_mean_std(actor, obs, trainer.cfg)[0]).mean(0))
        x = jax.random.normal(jax.random.PRNGKey(seed), (1024, obs.shape[-1]))
        mean = np.asarray(module.policy_mean_std(actor, x, trainer.cfg)[0])
        mean_spread.append(mean.std(0).mean())
        hidden_spread.append(float(last_hidden(module, actor, x, trainer.cfg).std(0).mean()))
    init = {rpo_sinekan: "amplitude_init", rpo_trukan: "coef_init"}.get(module)
    head = (
        f", --head-scale {trainer.cfg.head_scale:g} --{init.replace('_', '-')} "
        f"{getattr(trainer.cfg, init)}"
        if init
        else ""
    )
    if module is rpo_sinekan and trainer.cfg.freq_init != "reference":
        head += f" --freq-init {trainer.cfg.freq_init}"
    first = "; ".join(" ".join(f"{a:+.2f}" for a in m) for m in means)
    return (
        f"| {task} | {trainer.model}{head} | {first} | {np.mean(mean_spread):.4f} | "
        f"{np.mean(hidden_spread):.5f} |"
    )


def main(tasks: list[str]) -> int:
    print(
        "| task | model | first mean action, seeds 0; 1; 2 | its spread over the obs | "
        "last hidden layer's spread |\n| --- | --- | --- | --- | --- |"
    )
    for task in tasks:
        for module, flags in MODELS:
            print(describe(module, flags, task), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:] or ["PointMass", "CartpoleSwingup"]))
