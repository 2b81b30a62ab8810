"""Benchmark: env-only throughput, network cost, and trainer throughput, side by side.

    python bench.py                      # GPU size: HumanoidWalk, 4096 envs
    python bench.py --tiny               # CPU smoke size
    python bench.py --trainers           # also compile and time the four trainers

Prints one table and writes it as JSON (--out).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp

import common
import rpo_kan
import rpo_sinekan
import rpo_trukan

MODELS = {
    "TruKAN-Fixed": (rpo_trukan, {}),
    "TruKAN-Learnable": (rpo_trukan, {"learnable_knots": True}),
    "KAN": (rpo_kan, {}),
    "SineKAN": (rpo_sinekan, {}),
}


def timed(fn, *args, repeats: int):
    """(compile seconds, median run seconds) of a jitted fn."""
    start = time.time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_seconds = time.time() - start
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        start = time.time()
        jax.block_until_ready(compiled(*args))
        runs.append(time.time() - start)
    return compile_seconds, statistics.median(runs)


def env_only(task: str, num_envs: int, unroll: int, repeats: int, stagger: bool) -> dict:
    """Random actions through the vectorised env in a scanned loop: the trainers' ceiling.

    stagger=True is the training set-up (some env resets on most steps); False runs all envs
    in lockstep, so resets happen only once per episode."""
    env = common.make_env(task, num_envs)
    state, _ = jax.jit(lambda key: env.reset(key, stagger=stagger))(jax.random.PRNGKey(0))

    def rollout(state, key):
        def step(state, key):
            action = jax.random.uniform(key, (num_envs, env.action_size), minval=-1, maxval=1)
            state, out = env.step(state, action)
            return state, out.reward
        return jax.lax.scan(step, state, jax.random.split(key, unroll))

    compile_seconds, seconds = timed(rollout, state, jax.random.PRNGKey(1), repeats=repeats)
    return {"sps": num_envs * unroll / seconds, "compile_s": compile_seconds}


def mlp_width(params: int, obs: int, out: int) -> int:
    return min(range(4, 2048), key=lambda h: abs(obs * h + h * h + h * out + 2 * h + out - params))


def network_cost(batch: int, repeats: int) -> dict:
    """Forward + backward of each actor (67 obs -> 42 outputs) on one batch, in ms."""
    x = jax.random.normal(jax.random.PRNGKey(0), (batch, 67))
    results = {}
    for name, (module, overrides) in MODELS.items():
        cfg = dataclasses.replace(module.Config(task="walk"), **overrides).resolved()
        hidden = module.choose_hidden(67, 21, cfg)
        params = module.init_network(jax.random.PRNGKey(1), 67, 42, hidden, cfg)
        loss = lambda p, x, m=module, c=cfg: (m.apply_network(p, x, c) ** 2).mean()  # noqa: E731
        _, seconds = timed(jax.grad(loss), params, x, repeats=repeats)
        results[name] = {"ms": 1e3 * seconds, "params": rpo_trukan.count_params(params)}
    count = results["TruKAN-Fixed"]["params"]
    h = mlp_width(count, 67, 42)
    sizes = [67, h, h, 42]
    mlp = [(jnp.zeros((a, b)) + 0.01, jnp.zeros(b)) for a, b in zip(sizes[:-1], sizes[1:])]

    def mlp_loss(p, x):
        for i, (w, b) in enumerate(p):
            x = x @ w + b
            x = jnp.tanh(x) if i < 2 else x
        return (x ** 2).mean()

    _, seconds = timed(jax.grad(mlp_loss), mlp, x, repeats=repeats)
    results[f"MLP (h={h})"] = {"ms": 1e3 * seconds, "params": rpo_trukan.count_params(mlp)}
    return results


def trainer_throughput(task: str, num_envs: int, unroll: int) -> dict:
    """Steps/s of each trainer over two chunks of two iterations, after compiling."""
    results = {}
    for name, (module, overrides) in MODELS.items():
        cfg = dataclasses.replace(module.Config(task=task, num_envs=num_envs, unroll_length=unroll,
                                                eval_every=2 * num_envs * unroll), **overrides)
        trainer = module.make_train(cfg)
        runner = trainer.init(jax.random.PRNGKey(0))
        start = time.time()
        chunk = jax.jit(trainer.train_chunk).lower(runner).compile()
        compile_seconds = time.time() - start
        runner, _ = jax.block_until_ready(chunk(runner))
        start = time.time()
        runner, _ = jax.block_until_ready(chunk(chunk(runner)[0]))
        results[name] = {"sps": 4 * cfg.batch_size / (time.time() - start),
                         "compile_s": compile_seconds}
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="walk")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--unroll", type=int, default=16)
    parser.add_argument("--net-batch", type=int, default=4096 * 32)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--trainers", action="store_true", help="also time the four trainers")
    parser.add_argument("--tiny", action="store_true", help="CPU smoke size (8 envs, batch 256)")
    parser.add_argument("--out", default="bench.json")
    args = parser.parse_args(argv)
    if args.tiny:
        args.num_envs, args.net_batch, args.repeats, args.unroll = 8, 256, 2, 4
    device = jax.devices()[0].device_kind
    report = {"device": device, "task": args.task, "num_envs": args.num_envs,
              "env_only": env_only(args.task, args.num_envs, args.unroll, args.repeats, True),
              "env_only_lockstep": env_only(args.task, args.num_envs, args.unroll, args.repeats,
                                            False),
              "network": network_cost(args.net_batch, args.repeats)}
    if args.trainers:
        report["trainers"] = trainer_throughput(args.task, args.num_envs, args.unroll)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=2)

    env_sps = report["env_only"]["sps"]
    print(f"{device}, {common.resolve_task(args.task)}, {args.num_envs} envs")
    print(f"{'what':<28}{'steps/s':>12}{'x env-only':>12}{'compile s':>11}{'net ms':>9}{'params':>9}")
    print(f"{'env only (as training)':<28}{env_sps:>12,.0f}{1.0:>12.2f}"
          f"{report['env_only']['compile_s']:>11.1f}")
    lockstep = report["env_only_lockstep"]
    print(f"{'env only (lockstep)':<28}{lockstep['sps']:>12,.0f}{lockstep['sps'] / env_sps:>12.2f}"
          f"{lockstep['compile_s']:>11.1f}")
    for name, row in report.get("trainers", {}).items():
        print(f"{name:<28}{row['sps']:>12,.0f}{row['sps'] / env_sps:>12.2f}{row['compile_s']:>11.1f}"
              f"{report['network'][name]['ms']:>9.2f}{report['network'][name]['params']:>9,}")
    for name, row in report["network"].items():
        if name not in report.get("trainers", {}):
            print(f"{name + ' (net only)':<28}{'':>12}{'':>12}{'':>11}{row['ms']:>9.2f}{row['params']:>9,}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
