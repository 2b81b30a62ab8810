"""SineKAN-RPO: Robust Policy Optimization with SineKAN actor and critic.

One self-contained file (CleanRL style): config -> network -> RPO core -> make_train -> main;
common.py gives the env, the evaluator and the run harness. The rpo_*.py files differ only in
their network.

    python rpo_sinekan.py --task run
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

import common

# === Config ==================================================================================

# The paper's per-task settings (stand / walk / run); any other task uses walk's.
TASK_DEFAULTS = {
    "stand": {"zeta": 0.001, "ent_coef": 3e-3, "learning_rate": 2e-5},
    "walk": {"zeta": 0.1, "ent_coef": 2e-3, "learning_rate": 1e-3},
    "run": {"zeta": 0.2, "ent_coef": 2e-3, "learning_rate": 1e-3},
}

# --preset NAME sets these flags together, an explicit flag wins (docs/tuning.md); the core's
# are the same in every rpo file. paper: the defaults below. brax: Playground's Brax PPO for DM
# Control in this core's flags (the parity check), minibatch num_envs / 2 x 30 and 16 epochs:
# as many gradient steps per env step. tuned: what the ablation found best for the KAN models.
BRAX = {
    "gamma": 0.995,
    "unroll_length": 30,
    "num_minibatches": 2,
    "accumulate": 1,
    "update_epochs": 16,
    "ent_coef": 0.01,
    "clip_eps": 0.3,
    "zeta": 0.0,
    "learning_rate": 1e-3,
    "normalize_rewards": False,
    "reward_scale": 10.0,
    "clip_value": False,
    "weight_decay": 0.0,
    "max_grad_norm": 0.0,
    "adam_b2": 0.999,
}
CORE_PRESETS = {"paper": {}, "brax": BRAX, "tuned": {**BRAX, "tanh_mean": True}}
# tuned's network part: first actions near 0, hidden layers that see the input, low frequencies
PRESETS = common.merge_presets(
    CORE_PRESETS, {"tuned": {"head_scale": 0.01, "amplitude_init": "fan-in", "freq_init": "low"}}
)

_flag = common.flag  # a field with its --help text


@dataclasses.dataclass(frozen=True)
class Config:
    task: str = _flag(
        "stand",
        "stand, walk, run (MuJoCo Playground humanoids) or any playground "
        "DM Control Suite name, e.g. CartpoleSwingup",
    )
    preset: str = _flag("paper", common.preset_help(PRESETS), choices=tuple(PRESETS))
    seed: int = _flag(0, "random seed (seeds seed .. seed + num_seeds - 1 with --num-seeds)")
    num_seeds: int = _flag(1, "independent seeds trained together in one program (vmap)")
    total_steps: int = _flag(32_000_000, "environment steps to train for")
    num_envs: int = _flag(4096, "parallel training envs")
    num_eval_envs: int = _flag(128, "eval envs (one deterministic episode each)")
    eval_every: int = _flag(1_000_000, "env steps between evaluations, logs and checkpoints")
    eval_batch: int = _flag(
        1,
        "evaluate the policies of this many chunks together, in one program of eval_batch x "
        "num_eval_envs episodes, each as it would be alone; they are logged and checkpointed "
        "together. On a GPU an evaluation's steps, one after another, cost about what several "
        "side by side do",
    )
    unroll_length: int = _flag(16, "env steps per env per collected batch")
    num_minibatches: int = _flag(32, "minibatches per collected batch")
    accumulate: int = _flag(8, "minibatches whose gradients are averaged into one AdamW step")
    update_epochs: int = _flag(1, "passes over each collected batch (the paper: 1, 4 AdamW steps)")
    target_kl: float = _flag(
        0.0,
        "skip a batch's remaining epochs once one ends above this "
        "approx-KL (CleanRL's --target-kl); 0: off, as the paper",
    )
    gamma: float = _flag(0.97, "discount")
    gae_lambda: float = _flag(0.95, "GAE lambda")
    normalize_rewards: bool = _flag(
        True,
        "divide rewards by the running std of the discounted "
        "return (CleanRL), so the value clip is in its units",
    )
    reward_scale: float = _flag(
        1.0,
        "multiply rewards by this before GAE (Brax PPO's "
        "reward_scaling; --normalize-rewards divides it out again)",
    )
    normalize_advantages: bool = _flag(
        True, "standardise the advantages in each minibatch (CleanRL, Brax PPO)"
    )
    clip_eps: float = _flag(0.2, "PPO ratio clip and value clip")
    clip_value: bool = _flag(
        True,
        "clip the value loss around the rollout's values by clip_eps "
        "(PPO, CleanRL); --no-clip-value: plain squared error (Brax)",
    )
    vf_coef: float = _flag(0.5, "value loss weight")
    ent_coef: float | None = _flag(None, "entropy bonus (task default 3e-3/2e-3/2e-3)")
    zeta: float | None = _flag(
        None, "RPO perturbation z ~ U(-zeta, zeta) (task default 0.001/0.1/0.2)"
    )
    perturb: str = _flag(
        "rollout",
        "rollout: the paper's Algorithm 1, actions from N(mu+z, "
        "sigma), loss on N(mu, sigma); update: RPO/CleanRL, mu + a fresh z in "
        "every loss",
        choices=("rollout", "update"),
    )
    learning_rate: float | None = _flag(None, "AdamW learning rate (task default 2e-5/1e-3/1e-3)")
    adam_b1: float = _flag(0.9, "AdamW beta1")
    adam_b2: float = _flag(0.99, "AdamW beta2")
    adam_eps: float = _flag(1e-8, "AdamW epsilon")
    weight_decay: float = _flag(1e-4, "decoupled weight decay (on weight tensors, ndim >= 2)")
    max_grad_norm: float = _flag(0.5, "gradient-norm clip (0 disables)")
    clip_grads: str = _flag(
        "global",
        "what --max-grad-norm bounds: the norm of both networks' "
        "gradients together (PPO, CleanRL) or each network's apart "
        "(per-network: the value's scale cannot shrink the policy's step)",
        choices=("global", "per-network"),
    )
    policy_lr_scale: float = _flag(
        1.0, "the actor's learning rate is --learning-rate x this (the critic's is --learning-rate)"
    )
    tanh_mean: bool = _flag(False, "policy mean = tanh(network output), in the action range")
    min_std: float | None = _flag(
        None,
        "lower bound of the policy std (default: zeta with --perturb rollout, where a std that "
        "falls to about zeta collapses, docs/deviations.md; 1e-3 otherwise)",
    )
    max_std: float = _flag(1.0, "upper bound of the policy std (actions live in [-1, 1])")
    std_param: str = _flag(
        "sigmoid",
        "policy std from the network's raw output: min_std + (max_std - min_std) sigmoid(raw) "
        "(bounded; its gradient vanishes at the bounds) or min_std + softplus(raw) (no upper "
        "bound, as Brax PPO's)",
        choices=("sigmoid", "softplus"),
    )
    squash: str = _flag(
        "clip",
        "a Gaussian sample u as the action: clip(u, -1, 1) (CleanRL) or "
        "tanh(u) (Brax PPO; entropy bonus of tanh(u))",
        choices=("clip", "tanh"),
    )
    episode_length: int = _flag(common.EPISODE_LENGTH, "time limit (truncation, bootstrapped)")
    impl: str = _flag(
        "jax",
        "MJX implementation: jax (pure MJX, the paper's) or warp (needs warp-lang and a GPU)",
        choices=("jax", "warp"),
    )
    run_dir: str | None = _flag(
        None, "output directory (default runs/<model>-<task>-s<seed>-<time>)"
    )
    policy_params: int = _flag(50_000, "target policy parameter count for the automatic width")
    value_params: int = _flag(38_000, "target value parameter count for the automatic width")
    hidden: int | None = _flag(None, "hidden width (default: chosen to fit the two targets)")
    # --- network flags (SineKAN) -------------------------------------------------------------
    grid: int = _flag(
        5, "sine terms per edge (frequencies per layer); 5, the paper's (the code's: 8)"
    )
    layer_norm: bool = _flag(
        False,
        "LayerNorm before every SineKAN layer (off as in the "
        "SineKAN code and the paper's baseline)",
    )
    head_scale: float = _flag(
        1.0,
        "the actor's output layer times this at init: 1 as the SineKAN "
        "code (large constant first actions); 0.01 near 0 (docs/tuning.md)",
    )
    amplitude_init: str = _flag(
        "fan-out",
        "amplitudes / g / fan_out as the SineKAN code (hidden "
        "layers nearly blind to the input), or / g / sqrt(fan_in), an "
        "MLP's input sensitivity (docs/tuning.md)",
        choices=("fan-out", "fan-in"),
    )
    freq_init: str = _flag(
        "reference",
        "frequencies at init: g in the first layer, g / (G+1) after "
        "as the SineKAN code (later sines nearly flat over the inputs), g in "
        "every layer, or low: g / (G+1) in every layer (docs/tuning.md)",
        choices=("reference", "g", "low"),
    )

    def resolved(self) -> Config:
        """Fill the per-task defaults that were left unset, then the std's floor."""
        defaults = TASK_DEFAULTS.get(self.task, TASK_DEFAULTS["walk"])
        filled = {k: v for k, v in defaults.items() if getattr(self, k) is None}
        cfg = dataclasses.replace(self, **filled)
        if cfg.min_std is None:
            floor = max(cfg.zeta, 1e-3) if cfg.perturb == "rollout" else 1e-3
            cfg = dataclasses.replace(cfg, min_std=floor)
        return cfg

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def iterations_per_chunk(self) -> int:
        return max(1, round(self.eval_every / self.batch_size))


# === Network: SineKAN (Reinhardt et al.) =====================================================
# The contract: the names the RPO core and common.py call in this section. To bring your own
# network, replace the section and define these:
# - model_name(cfg) -> str: the name runs, tables and checkpoints carry;
# - KNOT_LEAVES: names of parameter leaves that are positions, not weights (no weight decay,
#   not counted for the width);
# - param_lr_scale(name, cfg) -> float: the learning-rate multiplier of a leaf so named;
# - validate_network(cfg): ValueError, one sentence, for network flags that cannot run;
# - init_network(key, in_size, out_size, hidden, cfg) -> a dict of arrays: the actor
#   (out_size = 2 x actions: the mean's and the std's raw outputs) or the critic (1);
# - apply_network(params, x, cfg): (..., in_size) -> (..., out_size);
# - edge_functions(layer, x, cfg) -> {"inputs", "phi", ["knots", "initial_knots"]} (optional:
#   a KAN's univariate edges, which edges.png draws).
# SineKAN has no knots and one learning rate: its KNOT_LEAVES = () and param_lr_scale's
# 1.0 are there only so that the core reads the same in every file.

# Constants of the SineKAN phase-grid scale R(G) = prod_{n=1}^{G-1} (A n^-K + C).
PHASE_A = 0.9724108095811765
PHASE_K = 0.9884401790754128
PHASE_C = 0.999449553483052


def model_name(cfg: Config) -> str:
    return "SineKAN"


KNOT_LEAVES: tuple[str, ...] = ()  # no knots: every leaf counts for the width


def param_lr_scale(name: str, cfg: Config) -> float:
    """Learning-rate multiplier for the parameter leaf `name`: one rate for all here."""
    return 1.0


def validate_network(cfg: Config) -> None:
    if cfg.grid < 1:
        raise ValueError(f"--grid must be >= 1, got {cfg.grid}")
    if cfg.head_scale <= 0:
        raise ValueError(f"--head-scale must be positive, got {cfg.head_scale}")


def sine_phases(fan_in: int, grid: int) -> jax.Array:
    """The fixed phase grid p_ig = (g / (G+1) + pi i / (I-1)) R(G), shape (I, G)."""
    g = jnp.arange(1, grid + 1)
    i = jnp.arange(fan_in)[:, None]
    scale = jnp.prod(PHASE_A * jnp.arange(1.0, grid) ** -PHASE_K + PHASE_C)
    return (g / (grid + 1) + jnp.pi * i / max(fan_in - 1, 1)) * scale


# sin t = sin r for r = t - 2 pi round(t / 2 pi) in [-pi, pi]; 2 pi in two parts, the first
# exact in 8 bits, so that k * TWO_PI_HI is exact and r keeps float32 accuracy for |t| < 1e4.
PI = float(jnp.pi)
TWO_PI_HI = 6.28125
TWO_PI_LO = 2 * PI - 6.28125
SINE_TAYLOR = (1, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800)  # (-1)^n / (2n+1)!


def reduced_angle(t: jax.Array) -> jax.Array:
    k = jnp.floor(t * (0.5 / PI) + 0.5)
    return t - k * TWO_PI_HI - k * TWO_PI_LO


def sine_of_reduced(r: jax.Array) -> jax.Array:
    """sin r for r in [-3 pi/2, 3 pi/2]: folded into [-pi/2, pi/2] (sin r = sin(pi - r)), then
    the Taylor polynomial to r^11, whose truncation error is (pi/2)^13 / 13! = 6e-8."""
    r = jnp.where(r > PI / 2, PI - r, jnp.where(r < -PI / 2, -PI - r, r))
    r = jnp.clip(r, -PI / 2, PI / 2)  # a no-op while float32 holds t's phase (|t| < 1e7)
    r2 = r * r
    poly = SINE_TAYLOR[-1]
    for c in SINE_TAYLOR[-2::-1]:
        poly = poly * r2 + c
    return r * poly


@jax.custom_jvp
def sine(t: jax.Array) -> jax.Array:
    """sin t from elementwise arithmetic, within 3e-7 of sin (its derivative of cos) for |t| <= 100
    (test_baselines): XLA's CPU sin is not vectorised, this is (docs/performance.md)."""
    return sine_of_reduced(reduced_angle(t))


@sine.defjvp
def sine_jvp(primals, tangents):
    """d sin t = cos t dt, with cos t = sin(r + pi/2) on the same reduced angle r."""
    r = reduced_angle(primals[0])
    return sine_of_reduced(r), sine_of_reduced(r + PI / 2) * tangents[0]


def sine_basis(x: jax.Array, freq: jax.Array, phases: jax.Array) -> jax.Array:
    """x (I, B), features first, freq (G,), phases (I, G) -> sin(w_g x_ib + p_ig), (G, I, B).
    The w_g x_ib as a (G, 1) @ (1, I B) outer product, whose gradients are two products of the
    (G, I B) cotangent with a vector: with the batch innermost these read rows of I B
    contiguous values, and the sine's arithmetic vectorises along the batch. Batch first, the
    same products read rows of G = 5 values and the network cost 1.5x as much on the CPU
    (docs/performance.md); as a broadcast, the frequencies' gradient was a slow reduction."""
    theta = (freq[:, None] @ x.reshape(1, -1)).reshape(-1, *x.shape)
    return sine(theta + phases.T[:, :, None])


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array) -> jax.Array:
    """Over the features of x (I, B)."""
    mean = x.mean(0)
    var = ((x - mean) ** 2).mean(0)
    return (x - mean) * jax.lax.rsqrt(var + 1e-5) * scale[:, None] + bias[:, None]


def init_layer(
    key: jax.Array, fan_in: int, fan_out: int, cfg: Config, first: bool, scale: float = 1.0
) -> dict:
    """As the SineKAN code: frequencies g in the first layer, g / (G+1) after (--freq-init g: g,
    low: g / (G+1) in all); amplitudes one draw per edge, N(0, 0.4^2) first, U(-1, 1) after, / g /
    fan_out (--amplitude-init fan-in: / g / sqrt(fan_in)); bias 1 / fan_out; both times scale."""
    g = jnp.arange(1, cfg.grid + 1, dtype=jnp.float32)
    shape = (fan_in, fan_out, 1)
    draw = (
        0.4 * jax.random.normal(key, shape)
        if first
        else jax.random.uniform(key, shape, minval=-1.0, maxval=1.0)
    )
    norm = fan_out if cfg.amplitude_init == "fan-out" else fan_in**0.5
    freq = (
        g
        if cfg.freq_init == "g" or (first and cfg.freq_init == "reference")
        else g / (cfg.grid + 1)
    )
    layer = {
        "freq": freq,
        "amplitude": draw / g / norm * scale,
        "bias": jnp.full(fan_out, scale / fan_out),
    }
    if cfg.layer_norm:
        layer |= {"ln_scale": jnp.ones(fan_in), "ln_bias": jnp.zeros(fan_in)}
    return layer


@jax.custom_vjp
def amplitudes_times_basis(amplitude: jax.Array, basis: jax.Array) -> jax.Array:
    """(O, G I) @ (G I, B). Its gradient uses the basis only as the left operand of a product
    over its rows: autodiff's amplitude gradient, gy @ basis^T, made XLA's CPU backend copy the
    basis transposed (recomputing the sine in it) for every minibatch when vmapped over seeds:
    SineKAN trained at 0.37x the MLP's rate on PointMass with it, 0.53x without
    (docs/performance.md)."""
    return amplitude @ basis


def amplitudes_times_basis_fwd(amplitude, basis):
    return amplitude @ basis, (amplitude, basis)


def amplitudes_times_basis_vjp(residuals, cotangent):
    amplitude, basis = residuals
    return (basis @ cotangent.T).T, amplitude.T @ cotangent


amplitudes_times_basis.defvjp(amplitudes_times_basis_fwd, amplitudes_times_basis_vjp)


def apply_layer(layer: dict, x: jax.Array, cfg: Config) -> jax.Array:
    """Features first: x (I, B) -> y (O, B), y_ob = sum_{i,g} A_iog sin(w_g x_ib + p_ig) + b_o,
    as one (O, G I) @ (G I, B) matmul."""
    if cfg.layer_norm:
        x = layer_norm(x, layer["ln_scale"], layer["ln_bias"])
    basis = sine_basis(x, layer["freq"], sine_phases(x.shape[0], cfg.grid))  # (G, I, B)
    fan_out = layer["bias"].shape[0]
    amplitude = layer["amplitude"].transpose(1, 2, 0).reshape(fan_out, -1)  # (O, G I)
    return amplitudes_times_basis(amplitude, basis.reshape(-1, x.shape[1])) + layer["bias"][:, None]


def edge_functions(layer: dict, x: jax.Array, cfg: Config) -> dict:
    """One layer's edges for `analyze.py edges`: x (B, I) -> the values the edges see (after any
    LayerNorm) and phi: (N, I) -> (N, I, O), every phi_io(u) = sum_g A_iog sin(w_g u + p_ig)."""
    u = layer_norm(x.T, layer["ln_scale"], layer["ln_bias"]).T if cfg.layer_norm else x
    phases = sine_phases(x.shape[-1], cfg.grid)
    return {
        "inputs": u,
        "phi": lambda grid: jnp.einsum(
            "gin,iog->nio", sine_basis(grid.T, layer["freq"], phases), layer["amplitude"]
        ),
    }


def init_network(key: jax.Array, in_size: int, out_size: int, hidden: int, cfg: Config) -> dict:
    sizes = [in_size, hidden, hidden, out_size]
    scales = [1.0, 1.0, cfg.head_scale if out_size > 1 else 1.0]  # the actor: several outputs
    keys = jax.random.split(key, 3)
    return {
        f"layer{i}": init_layer(keys[i], sizes[i], sizes[i + 1], cfg, i == 0, scales[i])
        for i in range(3)
    }


def apply_network(params: dict, x: jax.Array, cfg: Config) -> jax.Array:
    """x (..., in) -> (..., out) through the three layers, which take their inputs features
    first (apply_layer)."""
    lead = x.shape[:-1]
    h = x.reshape(-1, x.shape[-1]).T
    for i in range(3):
        h = apply_layer(params[f"layer{i}"], h, cfg)
    return h.T.reshape(lead + h.shape[:1])


# === RPO core (identical in every rpo_*.py file) =============================================


def network_sizes(
    obs_size: int, action_size: int, hidden: int, cfg: Config, knots: bool = True
) -> tuple[int, int]:
    """(policy, value) parameter counts from the init's shapes; knots=False: no KNOT_LEAVES."""
    key = jax.random.PRNGKey(0)
    actor = jax.eval_shape(lambda: init_network(key, obs_size, 2 * action_size, hidden, cfg))
    critic = jax.eval_shape(lambda: init_network(key, obs_size, 1, hidden, cfg))
    leave_out = () if knots else KNOT_LEAVES
    return common.count_params(actor, leave_out), common.count_params(critic, leave_out)


def choose_hidden(obs_size: int, action_size: int, cfg: Config) -> int:
    """The width that fits the policy and value budgets. Knots are not counted: the paper keeps
    every parameter but the knot configuration identical, so learnable knots come on top."""
    return common.width_for_budget(
        lambda h: network_sizes(obs_size, action_size, h, cfg, knots=False),
        (cfg.policy_params, cfg.value_params),
    )


def policy_mean_std(actor: dict, obs: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array]:
    # A bounded std: with clipped actions a wider Gaussian costs the policy nothing while the
    # entropy bonus pays for it (unbounded: mean log-std ~12 after 27M HumanoidWalk steps).
    mean, raw_std = jnp.split(apply_network(actor, obs, cfg), 2, axis=-1)
    mean = jnp.tanh(mean) if cfg.tanh_mean else mean  # past the clip a mean moves no action
    if cfg.std_param == "softplus":
        return mean, cfg.min_std + jax.nn.softplus(raw_std)
    return mean, cfg.min_std + (cfg.max_std - cfg.min_std) * jax.nn.sigmoid(raw_std)


def approx_kl(logp: jax.Array, logp_old: jax.Array) -> jax.Array:
    """E[(r - 1) - log r], r = p / p_old: the estimate of KL(old || new) PPO codes log, with
    log r bounded as in the surrogate (a collapsing std must not make it inf)."""
    log_ratio = jnp.clip(logp - logp_old, -20.0, 20.0)
    return (jnp.exp(log_ratio) - 1 - log_ratio).mean()


def value_fn(critic: dict, obs: jax.Array, cfg: Config) -> jax.Array:
    return apply_network(critic, obs, cfg)[..., 0]


def gaussian_log_prob(x: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    z = (x - mean) / std
    return (-0.5 * z**2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)


def to_action(u: jax.Array, cfg: Config) -> jax.Array:  # a sample or the mean, into [-1, 1]
    return jnp.tanh(u) if cfg.squash == "tanh" else jnp.clip(u, -1.0, 1.0)


def policy_entropy(mean: jax.Array, std: jax.Array, key: jax.Array, cfg: Config) -> jax.Array:
    """The Gaussian's entropy; --squash tanh adds log |tanh'(u)| at u ~ N(mean, std) (Brax)."""
    entropy = 0.5 + 0.5 * jnp.log(2 * jnp.pi) + jnp.log(std)
    if cfg.squash == "tanh":
        u = mean + std * jax.random.normal(key, mean.shape)
        entropy = entropy + 2 * (jnp.log(2.0) - u - jax.nn.softplus(-2 * u))
    return entropy.sum(-1)


def rpo_noise(key: jax.Array, shape: tuple, zeta: float) -> jax.Array:
    """The RPO perturbation z ~ U(-zeta, zeta), elementwise."""
    return jax.random.uniform(key, shape, minval=-zeta, maxval=zeta)


def gae_advantages(rewards, values, next_values, terminated, done, gamma, lam):
    """GAE over a (T, N) rollout -> (advantages, returns). next_values[t] is V of the obs that
    step t reached (before any auto-reset): bootstrapped at a time-limit truncation, cut at a
    termination; the recursion stops at every episode end (done = terminated or truncated)."""
    not_terminated = 1.0 - terminated.astype(values.dtype)
    not_done = 1.0 - done.astype(values.dtype)
    deltas = rewards + gamma * not_terminated * next_values - values

    def backward(next_advantage, step):
        delta, keep = step
        advantage = delta + gamma * lam * keep * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(values[0]), (deltas, not_done), reverse=True
    )
    return advantages, advantages + values


def clipped_policy_loss(logp, logp_old, advantages, clip_eps):
    """PPO clipped surrogate; returns (loss, approx_kl, clip_fraction)."""
    # A policy std near its floor can move logp by hundreds in one step; exp would then
    # overflow to inf and NaN every parameter through the global-norm clip.
    log_ratio = jnp.clip(logp - logp_old, -20.0, 20.0)
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(
        ratio * advantages, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantages
    )
    clip_fraction = (jnp.abs(ratio - 1) > clip_eps).mean()
    return -surrogate.mean(), approx_kl(logp, logp_old), clip_fraction


def clipped_value_loss(values, values_old, returns, clip_eps):
    """0.5 E[max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)]."""
    clipped = values_old + jnp.clip(values - values_old, -clip_eps, clip_eps)
    return 0.5 * jnp.maximum((values - returns) ** 2, (clipped - returns) ** 2).mean()


class Batch(NamedTuple):
    obs: jax.Array  # (..., obs) normalised with the rollout's statistics
    action: jax.Array  # (..., act) raw sample u, before to_action
    logp_old: jax.Array  # log-prob of action under the rollout's unperturbed N(mu, sigma)
    value_old: jax.Array
    advantage: jax.Array
    ret: jax.Array


def rpo_loss(params: dict, batch: Batch, key: jax.Array, cfg: Config, probe=None):
    """Clipped surrogate + clipped value loss - entropy bonus on one minibatch. probe, zeros
    {"mean", "log_std"} like the policy's (minibatch, act) outputs, is added to its mean and
    log-std: the loss's gradient with respect to it is the gradient at the distribution."""
    mean, std = policy_mean_std(params["actor"], batch.obs, cfg)
    if probe is not None:
        mean = mean + probe["mean"]
        std = std * jnp.exp(probe["log_std"])
    # how far the policy itself has moved from the rollout's, whatever RPO's z adds below
    kl_unperturbed = approx_kl(gaussian_log_prob(batch.action, mean, std), batch.logp_old)
    if cfg.perturb == "update":
        mean = mean + rpo_noise(key, mean.shape, cfg.zeta)
    logp = gaussian_log_prob(batch.action, mean, std)
    advantage = batch.advantage
    if cfg.normalize_advantages:
        advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
    pg_loss, kl, clip_fraction = clipped_policy_loss(logp, batch.logp_old, advantage, cfg.clip_eps)
    value = value_fn(params["critic"], batch.obs, cfg)
    v_loss = (
        clipped_value_loss(value, batch.value_old, batch.ret, cfg.clip_eps)
        if cfg.clip_value
        else 0.5 * ((value - batch.ret) ** 2).mean()
    )
    entropy = policy_entropy(mean, std, jax.random.fold_in(key, 1), cfg).mean()
    loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    metrics = {
        "policy_loss": pg_loss,
        "value_loss": v_loss,
        "entropy": entropy,
        "approx_kl": kl,
        "clip_fraction": clip_fraction,
        "std": std.mean(0),
        "kl_unperturbed": kl_unperturbed,
    }
    return loss, metrics


class AdamState(NamedTuple):
    count: jax.Array
    mu: Any
    nu: Any


def adamw_init(params: Any) -> AdamState:
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    return AdamState(jnp.zeros((), jnp.int32), zeros, zeros)


def adamw_update(grads, state: AdamState, params, learning_rates, decay_mask, cfg: Config):
    """One AdamW step with a per-leaf learning rate and decay mask (trees like params). Adam
    is elementwise, so a leaf's own rate acts exactly as a separate optimiser for its group."""
    count = state.count + 1
    mu = jax.tree_util.tree_map(
        lambda m, g: cfg.adam_b1 * m + (1 - cfg.adam_b1) * g, state.mu, grads
    )
    nu = jax.tree_util.tree_map(
        lambda v, g: cfg.adam_b2 * v + (1 - cfg.adam_b2) * g * g, state.nu, grads
    )
    mu_correction = 1 - cfg.adam_b1**count
    nu_correction = 1 - cfg.adam_b2**count

    def step(p, m, v, lr, decay):
        update = (m / mu_correction) / (jnp.sqrt(v / nu_correction) + cfg.adam_eps)
        return p - lr * (update + decay * cfg.weight_decay * p)

    params = jax.tree_util.tree_map(step, params, mu, nu, learning_rates, decay_mask)
    return params, AdamState(count, mu, nu)


def param_groups(params: dict, cfg: Config) -> tuple[Any, Any]:
    """Per-leaf learning rates (scaled by param_lr_scale, and the actor's by policy_lr_scale)
    and weight-decay mask: weight tensors (ndim >= 2) decay; biases, LayerNorm and knots
    (positions, not weights) do not."""

    def learning_rate(path, _):
        network = cfg.policy_lr_scale if path[0].key == "actor" else 1.0
        return cfg.learning_rate * network * param_lr_scale(path[-1].key, cfg)

    def decays(path, p):
        return float(p.ndim >= 2 and path[-1].key not in KNOT_LEAVES)

    learning_rates = jax.tree_util.tree_map_with_path(learning_rate, params)
    decay_mask = jax.tree_util.tree_map_with_path(decays, params)
    return learning_rates, decay_mask


def policy_output_metrics(at_policy: dict) -> dict:
    """From the loss's gradient at each sample's mean and log-std (rpo_loss's probe; leaves
    (..., act)): std_push, per action dimension minus the derivative of the loss with respect
    to a shift of every sample's log-std (> 0: a gradient step widens the policy; the
    Gaussian's entropy bonus adds exactly ent_coef), and std_grad_share, the log-std's part of
    the squared norm of that gradient."""
    mean_part, std_part = (jnp.sum(at_policy[k] ** 2) for k in ("mean", "log_std"))
    dims = tuple(range(at_policy["log_std"].ndim - 1))
    return {
        "std_push": -at_policy["log_std"].sum(dims),
        "std_grad_share": std_part / (mean_part + std_part + 1e-30),
    }


def global_norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(tree)))


def clip_by_global_norm(grads: Any, max_norm: float) -> tuple[Any, jax.Array]:
    norm = global_norm(grads)
    if max_norm <= 0:
        return grads, norm
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
    return jax.tree_util.tree_map(lambda g: g * scale, grads), norm


def clip_gradients(grads: dict, cfg: Config) -> tuple[dict, jax.Array]:
    """(grads clipped as --clip-grads says, the global norm before the clip)."""
    if cfg.clip_grads == "global":
        return clip_by_global_norm(grads, cfg.max_grad_norm)
    actor, _ = clip_by_global_norm(grads["actor"], cfg.max_grad_norm)
    critic, _ = clip_by_global_norm(grads["critic"], cfg.max_grad_norm)
    return {"actor": actor, "critic": critic}, global_norm(grads)


# === Training loop ===========================================================================


class RunnerState(NamedTuple):
    params: dict  # {"actor": ..., "critic": ...}
    opt_state: AdamState
    obs_stats: common.ObsStats
    reward_stats: common.ObsStats  # of the discounted return, for scale_rewards
    discounted_return: jax.Array  # (N,)
    env_state: common.EnvState
    obs: jax.Array  # (N, obs) raw observation to act on next
    key: jax.Array


class Transition(NamedTuple):
    obs: jax.Array  # raw
    action: jax.Array  # raw sample
    logp: jax.Array
    value: jax.Array
    out: common.StepResult  # reward, terminated/truncated, the pre-reset final_obs, episode stats


class Trainer(NamedTuple):
    """One seed's pure functions; common.train vmaps them over the seeds."""

    cfg: Config  # resolved: the per-task defaults filled in
    env: common.VecEnv
    hidden: int
    model: str
    sizes: dict  # policy_params, value_params (knots included) and knot_params
    init: Callable[[jax.Array], RunnerState]
    collect: Callable[[RunnerState], tuple[RunnerState, Batch, dict]]
    learn: Callable[[dict, AdamState, Batch, jax.Array], tuple[dict, AdamState, dict]]
    train_chunk: Callable[[RunnerState], tuple[RunnerState, dict]]
    evaluate: Callable[[RunnerState, jax.Array], dict]


def make_train(cfg: Config) -> Trainer:
    """Wire the core into scans: train_chunk runs iterations_per_chunk x (rollout, GAE, update)."""
    cfg = cfg.resolved()
    common.validate_flags(cfg)  # ValueError, one sentence, for a configuration that cannot run
    validate_network(cfg)
    env = common.make_env(cfg.task, cfg.num_envs, cfg.impl, cfg.episode_length, cfg.unroll_length)
    eval_env = common.make_env(cfg.task, cfg.num_eval_envs, cfg.impl, cfg.episode_length)
    hidden = cfg.hidden or choose_hidden(env.obs_size, env.action_size, cfg)
    policy, value = network_sizes(env.obs_size, env.action_size, hidden, cfg)
    weights = sum(network_sizes(env.obs_size, env.action_size, hidden, cfg, knots=False))
    sizes = {
        "policy_params": policy,
        "value_params": value,
        "knot_params": policy + value - weights,
    }
    updates_per_epoch = cfg.num_minibatches // cfg.accumulate
    minibatch_size = cfg.batch_size // cfg.num_minibatches

    def init(key: jax.Array) -> RunnerState:
        key, actor_key, critic_key, env_key = jax.random.split(key, 4)
        params = {
            "actor": init_network(actor_key, env.obs_size, 2 * env.action_size, hidden, cfg),
            "critic": init_network(critic_key, env.obs_size, 1, hidden, cfg),
        }
        env_state, obs = env.reset(env_key, stagger=True)
        return RunnerState(
            params,
            adamw_init(params),
            common.init_obs_stats(env.obs_size),
            common.init_obs_stats(1),
            jnp.zeros(cfg.num_envs),
            env_state,
            obs,
            key,
        )

    def env_step(runner: RunnerState, key: jax.Array):
        obs = common.normalize_obs(runner.obs_stats, runner.obs)
        mean, std = policy_mean_std(runner.params["actor"], obs, cfg)
        noise_key, sample_key = jax.random.split(key)
        shift = rpo_noise(noise_key, mean.shape, cfg.zeta) if cfg.perturb == "rollout" else 0.0
        action = mean + shift + std * jax.random.normal(sample_key, mean.shape)
        env_state, out = env.step(runner.env_state, to_action(action, cfg))
        transition = Transition(
            runner.obs,
            action,
            gaussian_log_prob(action, mean, std),
            value_fn(runner.params["critic"], obs, cfg),
            out,
        )
        return runner._replace(env_state=env_state, obs=out.obs), transition

    def minibatch_update(carry, minibatches):
        params, opt_state = carry
        batches, keys = minibatches  # (accumulate, minibatch, ...), (accumulate, 2)

        def accumulated_loss(params, probe):
            # The accumulated minibatches side by side (vmap) and one backward pass: the same
            # gradient as summing them one after another, in one wide GPU pass instead of a loop.
            losses, metrics = jax.vmap(lambda b, k, p: rpo_loss(params, b, k, cfg, p))(
                batches, keys, probe
            )
            return losses.mean(), metrics

        zeros = jnp.zeros(batches.action.shape)
        (grads, at_policy), metrics = jax.grad(accumulated_loss, argnums=(0, 1), has_aux=True)(
            params, {"mean": zeros, "log_std": zeros}
        )
        metrics = jax.tree_util.tree_map(lambda x: x.mean(0), metrics)  # over the accumulated
        metrics.update(
            policy_output_metrics(at_policy),
            grad_norm_policy=global_norm(grads["actor"]),
            grad_norm_value=global_norm(grads["critic"]),
        )
        grads, metrics["grad_norm"] = clip_gradients(grads, cfg)
        learning_rates, decay_mask = param_groups(params, cfg)
        params, opt_state = adamw_update(grads, opt_state, params, learning_rates, decay_mask, cfg)
        return (params, opt_state), metrics

    def update_epoch(carry, key):
        batch, params, opt_state, stopped = carry
        perm_key, loss_key = jax.random.split(key)
        perm = jax.random.permutation(perm_key, cfg.batch_size)
        shape = (updates_per_epoch, cfg.accumulate, minibatch_size)
        shuffled = jax.tree_util.tree_map(lambda x: x[perm].reshape(shape + x.shape[1:]), batch)
        keys = jax.random.split(loss_key, updates_per_epoch * cfg.accumulate).reshape(
            shape[:2] + (-1,)
        )
        updated, metrics = jax.lax.scan(minibatch_update, (params, opt_state), (shuffled, keys))
        metrics["epochs_run"] = cfg.update_epochs * (1.0 - stopped)  # learn's mean: the count
        if cfg.target_kl > 0:  # CleanRL's early stop: the epochs after one that ends above it skip
            updated = jax.tree_util.tree_map(
                lambda old, new: jnp.where(stopped, old, new), (params, opt_state), updated
            )
            stopped = stopped | (metrics["approx_kl"][-1] > cfg.target_kl)
        return (batch, *updated, stopped), metrics

    def collect(runner: RunnerState) -> tuple[RunnerState, Batch, dict]:
        """Roll out unroll_length steps of every env; GAE turns them into one flat batch."""
        key, rollout_key = jax.random.split(runner.key)
        runner = runner._replace(env_state=env.refill(runner.env_state))
        runner, traj = jax.lax.scan(
            env_step, runner, jax.random.split(rollout_key, cfg.unroll_length)
        )
        out = traj.out
        done = out.terminated | out.truncated
        stats = runner.obs_stats  # the rollout's statistics, so logp_old stays exact
        obs = common.normalize_obs(stats, traj.obs)
        final_obs = common.normalize_obs(stats, out.final_obs)
        next_values = value_fn(runner.params["critic"], final_obs, cfg)
        rewards = out.reward * cfg.reward_scale
        if cfg.normalize_rewards:
            reward_stats, discounted, rewards = common.scale_rewards(
                runner.reward_stats, runner.discounted_return, rewards, done, cfg.gamma
            )
            runner = runner._replace(reward_stats=reward_stats, discounted_return=discounted)
        advantages, returns = gae_advantages(
            rewards, traj.value, next_values, out.terminated, done, cfg.gamma, cfg.gae_lambda
        )
        batch = Batch(obs, traj.action, traj.logp, traj.value, advantages, returns)
        batch = jax.tree_util.tree_map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), batch)
        finished = out.episode_length > 0
        explained = 1 - jnp.var(returns - traj.value) / (jnp.var(returns) + 1e-8)
        metrics = {
            "explained_variance": explained,
            "episodes": finished.sum(),
            "episode_return_sum": jnp.where(finished, out.episode_return, 0.0).sum(),
        }
        runner = runner._replace(key=key, obs_stats=common.update_obs_stats(stats, traj.obs))
        return runner, batch, metrics

    def batch_kl(actor: dict, batch: Batch) -> jax.Array:
        """approx-KL of the unperturbed policy `actor` from the rollout's, over the batch."""
        mean, std = policy_mean_std(actor, batch.obs, cfg)
        return approx_kl(gaussian_log_prob(batch.action, mean, std), batch.logp_old)

    def learn(params: dict, opt_state: AdamState, batch: Batch, key: jax.Array):
        """update_epochs passes of minibatch AdamW steps over one collected batch."""
        (_, params, opt_state, _), metrics = jax.lax.scan(
            update_epoch,
            (batch, params, opt_state, jnp.array(False)),
            jax.random.split(key, cfg.update_epochs),
        )
        epochs_run = metrics.pop("epochs_run").mean()
        kl_last = batch_kl(params["actor"], batch)
        # After one pass: measured on the minibatch the second pass starts with, before its step
        # (a 1 / num_minibatches sample of the batch, as a full pass costs a forward per epoch).
        kl_unperturbed = metrics.pop("kl_unperturbed")  # (epochs, minibatch steps)
        kl_first = kl_unperturbed[1, 0] if cfg.update_epochs > 1 else kl_last
        metrics = jax.tree_util.tree_map(lambda x: x.mean((0, 1)), metrics)  # epochs, minibatches
        metrics.update(epochs_run=epochs_run, kl_first_epoch=kl_first, kl_last_epoch=kl_last)
        return params, opt_state, metrics

    def train_iteration(runner: RunnerState, _):
        key, learn_key = jax.random.split(runner.key)
        runner, batch, rollout_metrics = collect(runner._replace(key=key))
        params, opt_state, metrics = learn(runner.params, runner.opt_state, batch, learn_key)
        return runner._replace(params=params, opt_state=opt_state), {**metrics, **rollout_metrics}

    def train_chunk(runner: RunnerState):
        runner, metrics = jax.lax.scan(train_iteration, runner, None, cfg.iterations_per_chunk)
        episodes = metrics.pop("episodes").sum()
        returns = metrics.pop("episode_return_sum").sum()
        metrics = jax.tree_util.tree_map(lambda x: x.mean(0), metrics)  # over the iterations
        return runner, {
            **metrics,
            "train_episodes": episodes,
            "train_episode_return": returns / jnp.maximum(episodes, 1),
        }

    def deterministic_policy(policy, obs, _key):
        actor, stats = policy
        mean, _ = policy_mean_std(actor, common.normalize_obs(stats, obs), cfg)
        return to_action(mean, cfg)

    evaluate_policy = common.make_evaluator(eval_env, deterministic_policy)

    def evaluate(runner: RunnerState, key: jax.Array) -> dict:
        return evaluate_policy((runner.params["actor"], runner.obs_stats), key)

    return Trainer(
        cfg, env, hidden, model_name(cfg), sizes, init, collect, learn, train_chunk, evaluate
    )


# === Command line: common.run_main (flags, start or resume, the eval/checkpoint/log loop) ====


def main(argv: list[str] | None = None) -> int:
    return common.run_main(Config, make_train, __doc__.split("\n\n")[0], PRESETS, argv)


if __name__ == "__main__":
    sys.exit(main())
