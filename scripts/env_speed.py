"""Env-only throughput of Playground tasks on this machine: random actions through the raw
playground env (vmap, no auto-reset), a jitted 50-step scan, timed on its second call.

    python scripts/env_speed.py 384 WalkerWalk CheetahRun HopperHop FingerSpin

docs/results.md chose the CPU grid's tasks and budget with it.
"""

import sys
import time

import jax
from mujoco_playground import registry


def env_speed(name: str, n: int, steps: int = 50) -> tuple[float, float]:
    """(compile seconds, env steps/s) of n envs of `name` under random actions."""
    env = registry.load(name, config_overrides={"impl": "jax"})
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))

    def body(s, k):
        a = jax.random.uniform(k, (n, env.action_size), minval=-1, maxval=1)
        return jax.vmap(env.step)(s, a), s.reward.mean()

    run = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, steps)))
    start = time.time()
    state, _ = run(state, jax.random.PRNGKey(1))
    jax.block_until_ready(state)
    compile_seconds = time.time() - start
    start = time.time()
    state, _ = run(state, jax.random.PRNGKey(2))
    jax.block_until_ready(state)
    return compile_seconds, steps * n / (time.time() - start)


if __name__ == "__main__":
    num_envs = int(sys.argv[1])
    for task in sys.argv[2:]:
        seconds, rate = env_speed(task, num_envs)
        print(f"{task}: compile {seconds:.1f}s, {rate:,.0f} steps/s", flush=True)
