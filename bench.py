"""Benchmark: env-only throughput, network cost, and trainer throughput, side by side.

    python bench.py                      # GPU size: HumanoidWalk, 4096 envs
    python bench.py --tiny               # CPU smoke size
    python bench.py --trainers --brax    # also time the four trainers and Brax PPO
    python bench.py --profile            # also where the actors' time goes
    python bench.py --vs-brax --env-only # rpo_mlp.py --preset brax against brax_ppo.py, whole runs
    python bench.py --tuned-trainers --env-only  # every model's CPU-grid training rate at tuned

Prints one table and writes it as JSON (--out).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import analyze
import brax_ppo
import common
import rpo_kan
import rpo_mlp
import rpo_sinekan
import rpo_trukan

MODELS = {
    "TruKAN-Fixed": (rpo_trukan, {}),
    "TruKAN-Learnable": (rpo_trukan, {"learnable_knots": True}),
    "KAN": (rpo_kan, {}),
    "SineKAN": (rpo_sinekan, {}),
    "MLP": (rpo_mlp, {}),
}


def timed(fn, *args, repeats: int):
    """(compile seconds, median run seconds) of a jitted fn."""
    start = time.time()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_seconds = time.time() - start
    return compile_seconds, median_seconds(lambda: compiled(*args), repeats)


def median_seconds(call, repeats: int) -> float:
    """The median seconds of `repeats` calls of call(), after one warm-up call."""
    jax.block_until_ready(call())
    runs = []
    for _ in range(repeats):
        start = time.time()
        jax.block_until_ready(call())
        runs.append(time.time() - start)
    return statistics.median(runs)


def env_only(task: str, num_envs: int, unroll: int, repeats: int, stagger: bool) -> dict:
    """Random actions through the vectorised env in a scanned loop: the trainers' ceiling.

    stagger=True is the training set-up (some env resets on most steps); False runs all envs
    in lockstep, so resets happen only once per episode."""
    env = common.make_env(task, num_envs, refill_every=unroll)
    state, _ = jax.jit(lambda key: env.reset(key, stagger=stagger))(jax.random.PRNGKey(0))

    def rollout(state, key):  # as a trainer's: one refill of the fresh starts, unroll steps
        state = env.refill(state)

        def step(state, key):
            action = jax.random.uniform(key, (num_envs, env.action_size), minval=-1, maxval=1)
            state, out = env.step(state, action)
            return state, out.reward

        return jax.lax.scan(step, state, jax.random.split(key, unroll))

    compile_seconds, seconds = timed(rollout, state, jax.random.PRNGKey(1), repeats=repeats)
    return {"sps": num_envs * unroll / seconds, "compile_s": compile_seconds}


def reset_cost(task: str, num_envs: int, repeats: int) -> dict:
    """One batched env.reset against one batched env.step (zero actions), median ms: how many
    steps a reset costs. Some DM Control resets step the physics until it settles."""
    env = common.make_env(task, num_envs)
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    reset = jax.vmap(env.env.reset)
    step = jax.vmap(env.env.step)
    state = jax.jit(reset)(keys)
    _, reset_s = timed(reset, keys, repeats=repeats)
    _, step_s = timed(step, state, jnp.zeros((num_envs, env.action_size)), repeats=repeats)
    return {"reset_ms": 1e3 * reset_s, "step_ms": 1e3 * step_s, "reset_in_steps": reset_s / step_s}


def mlp_width(params: int, obs: int, out: int) -> int:
    return min(range(4, 2048), key=lambda h: abs(obs * h + h * h + h * out + 2 * h + out - params))


# The actors the network section times: each KAN with the paper's network flags and with
# --preset tuned's (TruKAN: --norm tanh instead of its LayerNorms), and per-output learnable
# knots; rpo_mlp's network is timed at the policy and the value budgets as the yardstick.
def network_variants() -> dict:
    networks = {}
    for name in ("TruKAN-Fixed", "TruKAN-Learnable", "KAN", "SineKAN"):
        module, overrides = MODELS[name]
        networks[name] = (module, overrides)
        networks[f"{name}, tuned"] = (module, {**module.PRESETS["tuned"], **overrides})
    networks["TruKAN per-output"] = (rpo_trukan, {"learnable_knots": True, "knots": "per-output"})
    return networks


NETWORKS = network_variants()


def actor(module, overrides: dict, out: int = 42, hidden: int | None = None):
    """(params, apply, info) of `module`'s network from 67 obs to `out` outputs, its width
    chosen for the policy budget unless given; info counts weights and, on top, knots."""
    cfg = dataclasses.replace(module.Config(task="walk"), **overrides).resolved()
    params = module.init_network(
        jax.random.PRNGKey(1), 67, out, hidden or module.choose_hidden(67, 21, cfg), cfg
    )
    weights = common.count_params(params, module.KNOT_LEAVES)
    info = {"params": weights, "knot_params": common.count_params(params) - weights}
    return params, functools.partial(module.apply_network, cfg=cfg), info


def loss_gradient(apply):
    return jax.grad(lambda params, x: (apply(params, x) ** 2).mean())


def network_cost(batch: int, repeats: int) -> dict:
    """Forward + backward of every KAN actor (67 obs -> 42 outputs) and of rpo_mlp's tanh MLP at
    the policy and value budgets (-> 42 and -> 1) on one batch, in ms, against the first MLP."""
    nets = {}
    kans = {name: actor(module, overrides) for name, (module, overrides) in NETWORKS.items()}
    for budget, out in ((kans["TruKAN-Fixed"][2]["params"], 42), (38_000, 1)):
        h = mlp_width(budget, 67, out)
        params, apply, info = actor(rpo_mlp, {}, out, h)
        nets[f"MLP h={h} ->{out}"] = (params, apply, {"params": info["params"]})
    nets = {**kans, **nets}  # the table's order; the policy-budget MLP stays the yardstick
    return interleaved_ms(
        {name: (loss_gradient(apply), params) for name, (params, apply, _) in nets.items()},
        batch,
        repeats,
        {name: info for name, (_, _, info) in nets.items()},
        yardstick=next(name for name in nets if name.startswith("MLP")),
    )


def seconds_in_turns(calls: dict, rounds: int, order: np.random.Generator) -> dict:
    """name -> the seconds of each of `rounds` calls of calls[name](), taken in turns: every
    round calls each once, in a new random order, so that no call always follows another and
    the drift of a noisy machine hits all alike."""
    seconds = {name: [] for name in calls}
    for _ in range(rounds):
        for name in order.permutation(list(calls)):
            start = time.perf_counter()
            jax.block_until_ready(calls[name]())
            seconds[name].append(time.perf_counter() - start)
    return seconds


def interleaved_ms(fns: dict, batch: int, repeats: int, info: dict, yardstick: str) -> dict:
    """name -> (fn, params), each fn(params, x) on one batch x: compiled, then timed in turns
    within every repeat (round robin, in a new random order each round), so that the drift of
    a noisy machine hits all alike. Each gets its median ms, 10-90% range, and the median
    over repeats of its time over the yardstick's time in the same repeat (x_mlp)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (batch, 67))
    compiled = {name: jax.jit(fn).lower(params, x).compile() for name, (fn, params) in fns.items()}
    calls = {name: functools.partial(compiled[name], fns[name][1], x) for name in fns}
    # the first round warms up and is dropped
    seconds = seconds_in_turns(calls, repeats + 1, np.random.default_rng(0))
    reference = np.array(seconds[yardstick][1:])
    results = {}
    for name, times in seconds.items():
        ms = 1e3 * np.array(times[1:])
        results[name] = {
            "ms": float(np.median(ms)),
            "ms_p10": float(np.percentile(ms, 10)),
            "ms_p90": float(np.percentile(ms, 90)),
            "x_mlp": float(np.median(ms / (1e3 * reference))),
            **info.get(name, {}),
        }
    return results


def module_copy(module, tag: str):
    """A second import of `module`, whose functions can be replaced without touching it."""
    spec = importlib.util.spec_from_file_location(f"{module.__name__}_{tag}", module.__file__)
    copy = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = copy  # dataclasses look their module up
    spec.loader.exec_module(copy)
    return copy


def network_profile(batch: int, repeats: int) -> dict:
    """Where the actors' time goes, in one interleaved loop against the policy-budget MLP: each
    actor's forward pass alone and forward + backward, and forward + backward with one piece
    replaced on a copy of its module: SineKAN with XLA's sin (jnp.sin), with its sine replaced
    by its argument, with its frequencies' gradient stopped, and batch first (its layout
    before its layers took their inputs features first); TruKAN-Fixed without LayerNorm,
    with its basis built in the layout (B, I, k+K) and transposed, and with its x^0 terms
    contracted as a column of ones in the basis instead of added to the bias; TruKAN-Learnable
    with its knots' gradient stopped (at the paper's and at --preset tuned's network flags);
    both TruKANs with no gradient into their first layer's LayerNorm and knots."""
    (
        with_sin,
        without_sine,
        fixed_freq,
        batch_first,
        edge_major,
        ones_column,
        frozen_knots,
        frozen_first,
    ) = (
        module_copy(module, tag)
        for module, tag in (
            (rpo_sinekan, "sin"),
            (rpo_sinekan, "arg"),
            (rpo_sinekan, "freq"),
            (rpo_sinekan, "bf"),
            (rpo_trukan, "bif"),
            (rpo_trukan, "ones"),
            (rpo_trukan, "knots"),
            (rpo_trukan, "first"),
        )
    )
    with_sin.sine = jnp.sin
    without_sine.sine = lambda t: t
    fixed_freq.sine_basis = lambda x, freq, phases: rpo_sinekan.sine_basis(
        x, jax.lax.stop_gradient(freq), phases
    )
    batch_first.apply_network = sinekan_batch_first
    edge_major.shared_basis_by_term = lambda x, knots, order: rpo_trukan.trukan_basis(
        x, knots, order
    )[..., 1:].transpose(0, 2, 1)
    ones_column.apply_layer = layer_with_a_column_of_ones
    frozen_knots.layer_knots = lambda layer, cfg: jax.lax.stop_gradient(
        rpo_trukan.layer_knots(layer, cfg)
    )
    frozen_first.apply_network = trukan_first_layer_frozen
    nets = {"MLP h=180 ->42": actor(rpo_mlp, {}, 42, 180)}
    nets.update(
        {
            name: actor(module, overrides)
            for name, (module, overrides) in MODELS.items()
            if name != "MLP"
        }
    )
    fns = {}
    for name, (params, apply, _) in nets.items():
        fns[name] = (loss_gradient(apply), params)
        fns[f"{name}, forward only"] = (apply, params)
    tuned = rpo_trukan.PRESETS["tuned"]
    for name, module, overrides in (
        ("SineKAN, jnp.sin", with_sin, {}),
        ("SineKAN, sine -> argument", without_sine, {}),
        ("SineKAN, frequencies' gradient stopped", fixed_freq, {}),
        ("SineKAN, batch first", batch_first, {}),
        ("TruKAN-Fixed, no LayerNorm", rpo_trukan, {"norm": "none"}),
        ("TruKAN-Fixed, basis (B, I, k+K) transposed", edge_major, {}),
        ("TruKAN-Fixed, x^0 as a column of ones", ones_column, {}),
        ("TruKAN-Learnable, tuned", rpo_trukan, {**tuned, "learnable_knots": True}),
        ("TruKAN-Learnable, knots' gradient stopped", frozen_knots, {"learnable_knots": True}),
        (
            "TruKAN-Learnable, tuned, knots' gradient stopped",
            frozen_knots,
            {**tuned, "learnable_knots": True},
        ),
        ("TruKAN-Fixed, first layer's LayerNorm frozen", frozen_first, {}),
        (
            "TruKAN-Learnable, first layer's LayerNorm and knots frozen",
            frozen_first,
            {"learnable_knots": True},
        ),
    ):
        params, apply, _ = actor(module, overrides)
        fns[name] = (loss_gradient(apply), params)
    return interleaved_ms(fns, batch, repeats, {}, yardstick="MLP h=180 ->42")


def sinekan_batch_first(params: dict, x: jax.Array, cfg) -> jax.Array:
    """SineKAN's network batch first, as before rpo_sinekan's layers took their inputs features
    first: each layer's w_g x_bi as a (B I, 1) @ (1, G) outer product, its frequencies'
    gradient a product of the (B I, G) cotangent with a vector, and one (B, I G) @ (I G, O)
    matmul."""
    h = x.reshape(-1, x.shape[-1])
    for i in range(3):
        layer = params[f"layer{i}"]
        if cfg.layer_norm:
            h = rpo_sinekan.layer_norm(h.T, layer["ln_scale"], layer["ln_bias"]).T
        theta = (h.reshape(-1, 1) @ layer["freq"][None]).reshape(*h.shape, -1)
        basis = rpo_sinekan.sine(theta + rpo_sinekan.sine_phases(h.shape[-1], cfg.grid))
        amplitude = layer["amplitude"].transpose(0, 2, 1).reshape(-1, layer["bias"].shape[0])
        h = basis.reshape(h.shape[0], -1) @ amplitude + layer["bias"]
    return h.reshape(x.shape[:-1] + h.shape[-1:])


def trukan_first_layer_frozen(params: dict, x: jax.Array, cfg) -> jax.Array:
    """rpo_trukan's network with no gradient into the parameters before its first contraction
    (the first LayerNorm's scale and bias, the first layer's knots): what it costs that an MLP
    never needs its first layer's input cotangent, and TruKAN's first basis does for them."""
    first = {
        name: leaf if name in ("coef", "bias") else jax.lax.stop_gradient(leaf)
        for name, leaf in params["layer0"].items()
    }
    return rpo_trukan.apply_network({**params, "layer0": first}, x, cfg)


def layer_with_a_column_of_ones(layer: dict, x: jax.Array, cfg) -> jax.Array:
    """TruKAN's shared-knot layer contracting its whole basis, x^0 as a stacked column of ones
    (what rpo_trukan.apply_layer adds to the bias instead: XLA's CPU backend materialises the
    ones and copies the stack)."""
    x = rpo_trukan.bounded_inputs(layer, x, cfg)
    knots = rpo_trukan.layer_knots(layer, cfg)
    basis = rpo_trukan.trukan_basis(x, knots, cfg.order).transpose(0, 2, 1)  # (B, k+1+K, I)
    coef = layer["coef"].transpose(2, 0, 1).reshape(-1, layer["coef"].shape[1])
    return basis.reshape(x.shape[0], -1) @ coef + layer["bias"]


def trainer_throughput(name: str, task: str, num_envs: int, unroll: int) -> dict:
    """Steps/s of one trainer at paper settings over two chunks of two iterations (no eval)."""
    module, overrides = MODELS[name]
    cfg = dataclasses.replace(
        module.Config(
            task=task, num_envs=num_envs, unroll_length=unroll, eval_every=2 * num_envs * unroll
        ),
        **overrides,
    )
    trainer = module.make_train(cfg)
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    start = time.time()
    chunk = jax.jit(trainer.train_chunk).lower(runner).compile()
    compile_seconds = time.time() - start
    runner, _ = jax.block_until_ready(chunk(runner))
    start = time.time()
    runner, _ = jax.block_until_ready(chunk(chunk(runner)[0]))
    return {"sps": 4 * cfg.batch_size / (time.time() - start), "compile_s": compile_seconds}


# --tuned-trainers: every model's training rate at --preset tuned at the CPU grid's size, on
# chunks of TUNED_ITERATIONS batches (no evaluation), 3 seeds in one program as a grid cell runs,
# and its networks' cost there: NETWORK_PASSES forward + backward passes per program, timed in
# NETWORK_ROUNDS turns.
TUNED_TASKS = ("PointMass", "CartpoleSwingup", "WalkerWalk")
TUNED_ITERATIONS = 4
NETWORK_PASSES = 10
NETWORK_ROUNDS = 20


def update_network_passes(module, trainer, params: dict):
    """A call of NETWORK_PASSES forward + backward passes of the actor and the critic on one of
    the trainer's minibatches (random observations), vmapped over the seeds of `params`, in a
    lax.scan as the update runs them: one program, its buffers allocated once. (Timed one pass
    per call instead, a pass cost up to twice as much on PointMass, the KANs' most: each call's
    fresh buffers.)"""
    cfg = trainer.cfg
    apply = functools.partial(module.apply_network, cfg=cfg)

    def loss(net, obs):
        return (apply(net["actor"], obs) ** 2).mean() + (apply(net["critic"], obs) ** 2).mean()

    gradients = jax.vmap(jax.grad(loss))

    def passes(params, obs):
        def one_pass(carry, _):
            grads = gradients(params, obs + carry)
            # a carry that depends on the gradients, so that no pass is hoisted out of the loop
            total = sum(jnp.sum(leaf) for leaf in jax.tree_util.tree_leaves(grads))
            return carry + 1e-30 * total, None

        return jax.lax.scan(one_pass, jnp.zeros(()), None, length=NETWORK_PASSES)[0]

    seeds = jax.tree_util.tree_leaves(params)[0].shape[0]
    minibatch = cfg.batch_size // cfg.num_minibatches
    obs = jax.random.normal(jax.random.PRNGKey(0), (seeds, minibatch, trainer.env.obs_size))
    return functools.partial(jax.jit(passes).lower(params, obs).compile(), params, obs)


def tuned_trainer_rates(tasks: tuple[str, ...], repeats: int) -> dict:
    """task -> model -> training env steps/s (all seeds) at --preset tuned and x_mlp_rate, the
    median over rounds of the MLP's chunk time over the model's in the same round (the chunks
    taken in turns, seconds_in_turns); net_ms, the networks' forward + backward per minibatch
    (update_network_passes), and net_x_mlp, the median over rounds of its time over the MLP's."""
    results = {}
    order = np.random.default_rng(0)
    for task in tasks:
        calls, steps, network_calls = {}, {}, {}
        for name, (module, overrides) in MODELS.items():
            argv = ["--preset", "tuned", "--task", task, "--num-seeds", "3", "--num-envs", "64"]
            cfg = common.parse_args(module.Config, argv, "", module.PRESETS)[0]
            cfg = dataclasses.replace(cfg, **overrides).resolved()
            cfg = dataclasses.replace(cfg, eval_every=TUNED_ITERATIONS * cfg.batch_size)
            trainer = module.make_train(cfg)
            runners = common.init_runners(trainer)
            chunk = jax.jit(jax.vmap(trainer.train_chunk)).lower(runners).compile()
            runners = jax.block_until_ready(chunk(runners)[0])  # warm, and past the first batch
            calls[name] = functools.partial(chunk, runners)
            steps[name] = cfg.num_seeds * TUNED_ITERATIONS * cfg.batch_size
            network_calls[name] = update_network_passes(module, trainer, runners.params)
        seconds = seconds_in_turns(calls, repeats, order)
        seconds_in_turns(network_calls, 1, order)  # warm-up round, dropped
        network_seconds = seconds_in_turns(network_calls, NETWORK_ROUNDS, order)
        mlp, mlp_network = np.array(seconds["MLP"]), np.array(network_seconds["MLP"])
        results[task] = {
            name: {
                "sps": float(steps[name] / np.median(times)),
                "x_mlp_rate": float(np.median(mlp / np.array(times))),
                "net_ms": float(1e3 * np.median(network_seconds[name]) / NETWORK_PASSES),
                "net_x_mlp": float(np.median(np.array(network_seconds[name]) / mlp_network)),
            }
            for name, times in seconds.items()
        }
    return results


EVAL_BATCHES = (1, 4, 8)


def evaluation_batch_seconds(trainer, batches: tuple[int, ...], repeats: int) -> dict:
    """--eval-batch D -> the median seconds of one call of the run's evaluation program
    (common.compile_evaluate: D policies' evaluations side by side), one seed."""
    runners = common.init_runners(trainer)
    sharding, replicated = common.seed_sharding(trainer.cfg, runners)
    policy = common.fetch((runners.params, runners.obs_stats))
    seconds = {}
    for batch in batches:
        batched = trainer._replace(cfg=dataclasses.replace(trainer.cfg, eval_batch=batch))
        evaluate = common.compile_evaluate(batched, runners, sharding, replicated)
        inputs = common.evaluation_inputs(batched.cfg, [policy] * batch, [0] * batch, sharding)
        call = functools.partial(evaluate, runners, *inputs)
        seconds[str(batch)] = median_seconds(call, repeats)
    return seconds


def trainer_phases(task: str, num_envs: int, unroll: int, repeats: int) -> dict:
    """Where TruKAN-Fixed's time goes: one rollout + GAE, one update (all epochs), and its
    run's evaluation program at each EVAL_BATCHES --eval-batch (at 1: one evaluation)."""
    trainer = rpo_trukan.make_train(
        rpo_trukan.Config(task=task, num_envs=num_envs, unroll_length=unroll)
    )
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    _, collect_s = timed(trainer.collect, runner, repeats=repeats)
    _, batch, _ = jax.jit(trainer.collect)(runner)
    _, learn_s = timed(trainer.learn, runner.params, runner.opt_state, batch, key, repeats=repeats)
    eval_batch_s = evaluation_batch_seconds(trainer, EVAL_BATCHES, repeats=1)
    eval_s = eval_batch_s["1"]  # one evaluation, as a run at --eval-batch 1 calls it
    cfg = trainer.cfg
    chunk_s = cfg.iterations_per_chunk * (collect_s + learn_s)
    return {
        "eval_batch_s": eval_batch_s,
        "collect_ms": 1e3 * collect_s,
        "learn_ms": 1e3 * learn_s,
        "eval_s": eval_s,
        "train_sps": cfg.batch_size / (collect_s + learn_s),
        "eval_share": eval_s / (chunk_s + eval_s),
        "sps_with_eval": cfg.iterations_per_chunk * cfg.batch_size / (chunk_s + eval_s),
    }


def brax_ppo_throughput(task: str, num_envs: int, tiny: bool) -> dict:
    """Playground's own Brax PPO (its DM Control config) at the same env count, for reference."""
    config = brax_ppo.playground_config(task)
    if tiny:
        config.batch_size = num_envs
        config.num_minibatches = 4
    config.num_envs = num_envs
    # three updates with an eval after each: Playground's 10 resets per eval would train ten
    # updates between two evals
    config.num_resets_per_eval = 1
    config.num_timesteps = 3 * brax_ppo.steps_per_update(config)
    config.num_evals = 4
    times = [time.time()]
    sps = []

    def progress(_, metrics):
        times.append(time.time())
        if "training/sps" in metrics:
            sps.append(brax_ppo.training_sps(metrics, config))

    brax_ppo.run(task, config, progress)
    return {
        "sps": statistics.median(sps),
        "compile_s": times[1] - times[0],
        "unroll": config.unroll_length,
        "updates_per_batch": config.num_updates_per_batch,
    }


# --vs-brax: our trainer at Brax PPO's settings and networks against Brax PPO itself, at the
# CPU grid's size, each a whole run (compile, training, an evaluation at its start and end).
VS_BRAX_TASK = "PointMass"
VS_BRAX_SIZE = ["--num-envs", "64", "--num-eval-envs", "16", "--total-steps", "307200",
                "--eval-every", "307200", "--seed", "0"]  # fmt: skip


def versus_brax(repeats: int) -> dict:
    """rpo_mlp.py --preset brax and brax_ppo.py one after the other on VS_BRAX_TASK, `repeats`
    pairs: each run's training env steps/s and wall time, and the median over pairs of ours
    over Brax PPO's (single pairs on a shared 2-core VM differ by a fifth)."""
    root = Path(__file__).resolve().parent
    commands = {
        "ours": [sys.executable, "rpo_mlp.py", "--preset", "brax"],
        "brax_ppo": [sys.executable, "brax_ppo.py"],
    }
    pairs = []
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(repeats):
            runs = {}
            for name, command in commands.items():
                run_dir = Path(tmp) / f"{name}-{pair}"
                start = time.time()
                subprocess.run(
                    [*command, "--task", VS_BRAX_TASK, *VS_BRAX_SIZE, "--run-dir", str(run_dir)],
                    cwd=root,
                    check=True,
                    stdout=subprocess.DEVNULL,
                )
                runs[name] = run_summary(run_dir, time.time() - start)
            runs["sps_ratio"] = runs["ours"]["train_sps"] / runs["brax_ppo"]["train_sps"]
            runs["wall_ratio"] = runs["ours"]["wall_s"] / runs["brax_ppo"]["wall_s"]
            pairs.append(runs)
    return {
        "pairs": pairs,
        "sps_ratio": statistics.median(p["sps_ratio"] for p in pairs),
        "wall_ratio": statistics.median(p["wall_ratio"] for p in pairs),
    }


def run_summary(run_dir: Path, wall_s: float) -> dict:
    """A finished run's training env steps/s (analyze.py table's) and its wall time."""
    config, records = common.run_records(run_dir)
    sps = analyze.train_rate([analyze.Run(config, records)])
    return {"train_sps": float(sps.replace(",", "")), "wall_s": wall_s}


NAME_WIDTH = 36  # the table's first column: the longest row name fits


def print_table(report: dict) -> None:
    env_sps = report["env_only"]["sps"]
    brax_sps = report.get("brax_ppo", {}).get("sps")
    rows = [("env only (as training)", report["env_only"], None)]
    if "env_only_lockstep" in report:
        rows.append(("env only (lockstep)", report["env_only_lockstep"], None))
    if brax_sps:
        rows.append(("Brax PPO", report["brax_ppo"], None))
    network = report.get("network", {})
    rows += [(name, row, network.get(name)) for name, row in report.get("trainers", {}).items()]
    rows += [
        (name + " (net only)", None, net)
        for name, net in network.items()
        if name not in report.get("trainers", {})
    ]
    print(f"{report['device']}, {common.resolve_task(report['task'])}, {report['num_envs']} envs")
    print(
        f"{'what':<{NAME_WIDTH}}{'steps/s':>11}{'x env':>7}{'x Brax':>8}{'compile s':>10}"
        f"{'net ms':>8}{'(10-90%)':>16}{'x MLP':>7}{'params':>8}"
    )
    for name, speed, net in rows:
        cells = [f"{name:<{NAME_WIDTH}}"]
        if speed:
            cells += [
                f"{speed['sps']:>11,.0f}",
                f"{speed['sps'] / env_sps:>7.2f}",
                f"{speed['sps'] / brax_sps:>8.2f}" if brax_sps else f"{'-':>8}",
                f"{speed['compile_s']:>10.1f}",
            ]
        else:
            cells += [f"{'':>11}{'':>7}{'':>8}{'':>10}"]
        if net:
            spread = f"({net['ms_p10']:.1f}-{net['ms_p90']:.1f})"
            cells += [
                f"{net['ms']:>8.2f}",
                f"{spread:>16}",
                f"{net['x_mlp']:>7.2f}",
                f"{net['params']:>8,}",
            ]
        print("".join(cells))
    for name, net in report.get("profile", {}).items():
        spread = f"({net['ms_p10']:.1f}-{net['ms_p90']:.1f})"
        label = "profile: " + name  # its ms under the rows' net ms
        print(f"{label:<{NAME_WIDTH + 36}}{net['ms']:>8.2f}{spread:>16}{net['x_mlp']:>7.2f}")
    if "reset_cost" in report:
        cost = report["reset_cost"]
        print(
            f"one batched reset {cost['reset_ms']:.2f} ms = {cost['reset_in_steps']:.1f} "
            f"batched steps ({cost['step_ms']:.2f} ms)"
        )
    if "vs_brax" in report:
        vs = report["vs_brax"]
        for pair in vs["pairs"]:
            print(
                f"{VS_BRAX_TASK} at 64 envs, 307,200 steps: rpo_mlp.py --preset brax trains at "
                f"{pair['ours']['train_sps']:,.0f} env steps/s, brax_ppo.py at "
                f"{pair['brax_ppo']['train_sps']:,.0f} ({pair['sps_ratio']:.2f}x); whole runs "
                f"{pair['ours']['wall_s']:.0f} s and {pair['brax_ppo']['wall_s']:.0f} s "
                f"({pair['wall_ratio']:.2f}x the time)"
            )
        print(
            f"median over {len(vs['pairs'])} pairs: {vs['sps_ratio']:.2f}x Brax PPO's training "
            f"rate, {vs['wall_ratio']:.2f}x its wall time"
        )
    for task, rates in report.get("tuned_trainers", {}).items():
        cells = ", ".join(
            f"{name} {r['sps']:,.0f} ({r['x_mlp_rate']:.2f}x)" for name, r in rates.items()
        )
        print(f"--preset tuned on {task}, steps/s (x the MLP's rate): {cells}")
        cells = ", ".join(
            f"{name} {r['net_ms']:.2f} ({r['net_x_mlp']:.2f}x)" for name, r in rates.items()
        )
        print(f"--preset tuned on {task}, networks' ms per minibatch (x the MLP's): {cells}")
    if "phases" in report:
        ph = report["phases"]
        learn_share = ph["learn_ms"] / (ph["collect_ms"] + ph["learn_ms"])
        print(
            f"TruKAN-Fixed per batch: rollout + GAE {ph['collect_ms']:.0f} ms, update "
            f"{ph['learn_ms']:.0f} ms ({100 * learn_share:.0f}% of training); one evaluation "
            f"{ph['eval_s']:.1f} s = {100 * ph['eval_share']:.0f}% of a chunk's wall time, "
            f"{ph['sps_with_eval']:,.0f} steps/s with it"
        )
        if "eval_batch_s" in ph:
            chunk_s = ph["eval_s"] * (1 / ph["eval_share"] - 1)  # the training of one chunk
            cells = []
            for batch, seconds in ph["eval_batch_s"].items():
                each = seconds / int(batch)
                share = each / (chunk_s + each)
                cells.append(
                    f"{batch}: {seconds:.1f} s ({each:.1f} s each, {100 * share:.0f}% of a chunk)"
                )
            print(f"TruKAN-Fixed's evaluation program by --eval-batch: {', '.join(cells)}")


def previous_report(path: str, report: dict) -> dict:
    """The report in `path` when it was measured on the same device, task and size."""
    try:
        with open(path) as f:
            previous = json.load(f)
    except (OSError, ValueError):
        return report
    same = all(previous.get(k) == v for k, v in report.items())
    return previous if same else report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="walk")
    parser.add_argument("--num-envs", type=int, default=4096)
    parser.add_argument("--unroll", type=int, default=16)
    parser.add_argument("--net-batch", type=int, default=4096 * 32)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--trainers", action="store_true", help="also time the four trainers")
    parser.add_argument("--brax", action="store_true", help="also time Playground's Brax PPO")
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also time the actors' forward passes and pieces (network_profile)",
    )
    parser.add_argument(
        "--vs-brax",
        action="store_true",
        help="rpo_mlp.py --preset brax against brax_ppo.py, whole runs one after the other "
        f"({VS_BRAX_TASK}, 64 envs, 307,200 steps, one seed), --repeats pairs",
    )
    parser.add_argument(
        "--tuned-trainers",
        action="store_true",
        help="every model's training steps/s at --preset tuned on the CPU grid's tasks and size, "
        "in turns, against the MLP's",
    )
    parser.add_argument("--tiny", action="store_true", help="CPU smoke size (8 envs, batch 256)")
    parser.add_argument(
        "--env-only",
        action="store_true",
        help="only the env sections: reset cost, staggered and lockstep env-only",
    )
    parser.add_argument("--out", default="bench.json")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the sections already in --out (same device, task and size)",
    )
    args = parser.parse_args(argv)
    if args.tiny:
        args.num_envs = 8
        args.net_batch = 256
        args.repeats = 2
        args.unroll = 4
    report = {
        "device": jax.devices()[0].device_kind,
        "task": args.task,
        "num_envs": args.num_envs,
        "unroll": args.unroll,
    }
    report = previous_report(args.out, report) if args.resume else report
    sections = {  # the table's core first, so a run cut short keeps the most
        "env_only": lambda: env_only(args.task, args.num_envs, args.unroll, args.repeats, True),
        "reset_cost": lambda: reset_cost(args.task, args.num_envs, args.repeats),
    }
    if not args.env_only:
        sections["network"] = lambda: network_cost(args.net_batch, args.repeats)
    if args.profile and not args.env_only:
        sections["profile"] = lambda: network_profile(args.net_batch, args.repeats)
    trainers = {
        f"trainers/{name}": functools.partial(
            trainer_throughput, name, args.task, args.num_envs, args.unroll
        )
        for name in MODELS
    }
    if args.trainers:  # TruKAN-Fixed against Brax PPO first
        sections["trainers/TruKAN-Fixed"] = trainers.pop("trainers/TruKAN-Fixed")
    if args.brax:
        sections["brax_ppo"] = lambda: brax_ppo_throughput(args.task, args.num_envs, args.tiny)
    if args.trainers:  # where TruKAN-Fixed's time goes, then the other models
        sections["phases"] = lambda: trainer_phases(
            args.task, args.num_envs, args.unroll, args.repeats
        )
        sections.update(trainers)
    if args.vs_brax:
        sections["vs_brax"] = lambda: versus_brax(args.repeats)
    if args.tuned_trainers:
        tasks = TUNED_TASKS[:1] if args.tiny else TUNED_TASKS
        sections["tuned_trainers"] = lambda: tuned_trainer_rates(tasks, args.repeats)
    sections["env_only_lockstep"] = lambda: env_only(
        args.task, args.num_envs, args.unroll, args.repeats, False
    )
    for name, measure in sections.items():  # written as it goes, so a cut-off run keeps its part
        group, _, leaf = name.rpartition("/")
        into = report.setdefault(group, {}) if group else report
        if leaf in into:
            print(f"{name}: kept from {args.out}")
            continue
        into[leaf] = measure()
        print(f"{name}: {json.dumps(into[leaf])}", flush=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    print_table(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
