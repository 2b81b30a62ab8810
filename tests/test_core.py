"""The RPO core every rpo_*.py file repeats (tested on rpo_trukan's copy; the copies are
checked identical): AdamW against optax, GAE against a numpy loop, the losses against hand-
computed numbers, the rollout, the update's early stop and diagnostics, the presets."""

import dataclasses
import inspect

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import integrate, stats

import common
import rpo_kan
import rpo_mlp
import rpo_sinekan
import rpo_trukan
import rpo_trukan as R

CFG = R.Config(task="stand").resolved()


def test_adamw_matches_optax_with_two_groups_and_weight_decay():
    cfg = dataclasses.replace(CFG, learning_rate=3e-3, weight_decay=1e-2)
    keys = jax.random.split(jax.random.PRNGKey(6), 3)
    params = {
        "layer0": {
            "coef": jax.random.normal(keys[0], (4, 3, 9)),
            "bias": jnp.ones(3),
            "knot_logits": jax.random.normal(keys[1], (4, 6)),
        }
    }
    labels = {"layer0": {"coef": "main", "bias": "main", "knot_logits": "slow"}}
    # Weight decay on the coefficients only: knots are positions, biases are not weights.
    mask = {"layer0": {"coef": True, "bias": False, "knot_logits": False}}
    reference = optax.multi_transform(
        {
            "main": optax.adamw(3e-3, b1=0.9, b2=0.99, eps=1e-8, weight_decay=1e-2, mask=mask),
            "slow": optax.adamw(3e-4, b1=0.9, b2=0.99, eps=1e-8, weight_decay=1e-2, mask=mask),
        },
        labels,
    )
    ref_params, ref_state = params, reference.init(params)
    ours, state = params, R.adamw_init(params)
    learning_rates, decay_mask = R.param_groups(params, cfg)
    for step in range(20):
        key = jax.random.PRNGKey(100 + step)
        grads = jax.tree_util.tree_map(lambda p, key=key: jax.random.normal(key, p.shape), params)
        updates, ref_state = reference.update(grads, ref_state, ref_params)
        ref_params = optax.apply_updates(ref_params, updates)
        ours, state = R.adamw_update(grads, state, ours, learning_rates, decay_mask, cfg)
    chex.assert_trees_all_close(ours, ref_params, rtol=1e-6, atol=1e-6)


def test_policy_lr_scale_scales_the_actors_rates_only():
    cfg = dataclasses.replace(CFG, learning_rate=1e-3, policy_lr_scale=0.25, learnable_knots=True)
    params = {
        "actor": R.init_network(jax.random.PRNGKey(0), 3, 4, 5, cfg),
        "critic": R.init_network(jax.random.PRNGKey(1), 3, 1, 5, cfg),
    }
    rates = R.param_groups(params, cfg)[0]
    assert float(rates["actor"]["layer0"]["coef"]) == pytest.approx(2.5e-4)
    assert float(rates["actor"]["layer0"]["knot_logits"]) == pytest.approx(2.5e-5)  # knots: / 10
    assert float(rates["critic"]["layer2"]["coef"]) == pytest.approx(1e-3)
    assert float(rates["critic"]["layer0"]["knot_logits"]) == pytest.approx(1e-4)


@pytest.mark.parametrize("how", ["global", "per-network"])
def test_clip_gradients_bounds_the_global_norm_or_each_networks(how):
    cfg = dataclasses.replace(CFG, max_grad_norm=1.0, clip_grads=how)
    grads = {
        "actor": {"w": jnp.full((4,), 0.25)},  # norm 0.5: under the bound alone
        "critic": {"w": jnp.full((4,), 2.0)},
    }  # norm 4
    clipped, norm = R.clip_gradients(grads, cfg)
    np.testing.assert_allclose(norm, np.hypot(0.5, 4.0), rtol=1e-6)  # the norm before the clip
    if how == "global":  # one scale for both: the policy's step shrinks with the value's
        np.testing.assert_allclose(R.global_norm(clipped), 1.0, rtol=1e-5)
        np.testing.assert_allclose(clipped["actor"]["w"], 0.25 / np.hypot(0.5, 4.0), rtol=1e-5)
    else:  # the policy keeps its step, the value is bounded alone
        np.testing.assert_allclose(clipped["actor"]["w"], 0.25, rtol=1e-6)
        np.testing.assert_allclose(R.global_norm(clipped["critic"]), 1.0, rtol=1e-5)


def numpy_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    T, N = rewards.shape
    advantages = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if terminated[t, n]:
                delta, running = rewards[t, n] - values[t, n], 0.0
            else:
                delta = rewards[t, n] + gamma * next_values[t, n] - values[t, n]
                if truncated[t, n]:
                    running = 0.0
            running = delta + gamma * lam * running
            advantages[t, n] = running
    return advantages, advantages + values


def test_gae_matches_a_numpy_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(7)
    T, N = 12, 5
    rewards, values, next_values = (rng.normal(size=(T, N)).astype(np.float32) for _ in range(3))
    terminated = rng.random((T, N)) < 0.15
    truncated = (rng.random((T, N)) < 0.15) & ~terminated
    assert terminated.any() and truncated.any()
    adv, ret = R.gae_advantages(
        jnp.asarray(rewards),
        jnp.asarray(values),
        jnp.asarray(next_values),
        jnp.asarray(terminated),
        jnp.asarray(terminated | truncated),
        0.97,
        0.95,
    )
    ref_adv, ref_ret = numpy_gae(rewards, values, next_values, terminated, truncated, 0.97, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_clipped_losses_against_hand_computed_values():
    logp = jnp.array([0.1, -0.3])
    advantages = jnp.array([1.0, -2.0])
    loss, approx_kl, clip_fraction = R.clipped_policy_loss(logp, jnp.zeros(2), advantages, 0.2)
    # ratios e^0.1 = 1.105171 (inside the clip) and e^-0.3 = 0.740818 (clipped to 0.8):
    # -(1.105171 * 1 + min(0.740818 * -2, 0.8 * -2)) / 2 = -(1.105171 - 1.6) / 2
    np.testing.assert_allclose(loss, 0.2474145, rtol=1e-6)
    np.testing.assert_allclose(
        approx_kl, ((1.105171 - 1 - 0.1) + (0.740818 - 1 + 0.3)) / 2, rtol=1e-5
    )
    np.testing.assert_allclose(clip_fraction, 0.5)
    v_loss = R.clipped_value_loss(
        jnp.array([1.0, 2.0]), jnp.array([0.5, 2.1]), jnp.array([1.5, 1.0]), 0.2
    )
    # max(0.25, (0.7 - 1.5)^2 = 0.64) and max(1, (2.0 - 1)^2 = 1) -> 0.5 * (0.64 + 1) / 2
    np.testing.assert_allclose(v_loss, 0.41, rtol=1e-6)


def constant_actor(cfg, mean, raw_std):
    """An actor whose output is its bias: zero coefficients make every edge vanish."""
    params = R.init_network(jax.random.PRNGKey(0), 2, 2, 3, cfg)
    params = jax.tree_util.tree_map(jnp.zeros_like, params)
    params["layer2"]["bias"] = jnp.array([mean, raw_std])
    return params


@pytest.mark.parametrize("perturb", ["rollout", "update"])
def test_rpo_loss_against_hand_computed_values(perturb):
    cfg = dataclasses.replace(
        CFG, perturb=perturb, zeta=0.5, ent_coef=0.01, vf_coef=0.5, norm="none"
    )
    actor = constant_actor(cfg, 0.2, 0.0)  # mu = 0.2, sigma = 1e-3 + (1 - 1e-3) sigmoid(0)
    critic = jax.tree_util.tree_map(
        jnp.zeros_like, R.init_network(jax.random.PRNGKey(1), 2, 1, 3, cfg)
    )
    sigma = 1e-3 + (1 - 1e-3) * 0.5
    action = np.array([[0.5], [-0.4]])
    logp_old = np.array([-1.0, -0.5])
    adv = np.array([1.0, 3.0])
    batch = R.Batch(
        obs=jnp.zeros((2, 2)),
        action=jnp.asarray(action),
        logp_old=jnp.asarray(logp_old),
        value_old=jnp.array([0.1, -0.1]),
        advantage=jnp.asarray(adv),
        ret=jnp.array([1.0, 0.0]),
    )
    key = jax.random.PRNGKey(8)
    loss, metrics = R.rpo_loss({"actor": actor, "critic": critic}, batch, key, cfg)

    mu = 0.2 + (np.asarray(R.rpo_noise(key, (2, 1), 0.5)) if perturb == "update" else 0.0)
    logp = (-0.5 * ((action - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)).sum(-1)
    norm_adv = (adv - adv.mean()) / (adv.std() + 1e-8)  # = [-1, 1]
    ratio = np.exp(logp - logp_old)
    pg = -np.minimum(ratio * norm_adv, np.clip(ratio, 0.8, 1.2) * norm_adv).mean()
    # V = 0 everywhere: clipped V_old + clip(-V_old) = 0 too, so 0.5 * mean(R^2) = 0.25
    entropy = 0.5 + 0.5 * np.log(2 * np.pi) + np.log(sigma)
    np.testing.assert_allclose(metrics["policy_loss"], pg, rtol=1e-5)
    np.testing.assert_allclose(metrics["value_loss"], 0.25, rtol=1e-6)
    np.testing.assert_allclose(metrics["entropy"], entropy, rtol=1e-6)
    np.testing.assert_allclose(loss, pg + 0.5 * 0.25 - 0.01 * entropy, rtol=1e-5)
    if perturb == "update":  # a fresh z per evaluation: another key, another loss
        other, _ = R.rpo_loss({"actor": actor, "critic": critic}, batch, jax.random.PRNGKey(9), cfg)
        assert float(other) != float(loss)


def test_no_clip_value_is_the_plain_squared_error_in_the_rpo_loss():
    cfg = dataclasses.replace(CFG, zeta=0.0, norm="none")
    actor = constant_actor(cfg, 0.2, 0.0)
    critic = jax.tree_util.tree_map(
        jnp.zeros_like, R.init_network(jax.random.PRNGKey(1), 2, 1, 3, cfg)
    )
    critic["layer2"]["bias"] = jnp.array([1.0])  # V = 1 everywhere
    batch = R.Batch(
        obs=jnp.zeros((2, 2)),
        action=jnp.zeros((2, 1)),
        logp_old=jnp.zeros(2),
        value_old=jnp.array([0.1, -0.1]),
        advantage=jnp.array([1.0, 3.0]),
        ret=jnp.array([1.0, 0.0]),
    )
    losses = {
        clip: R.rpo_loss(
            {"actor": actor, "critic": critic},
            batch,
            jax.random.PRNGKey(0),
            dataclasses.replace(cfg, clip_value=clip),
        )[1]["value_loss"]
        for clip in (True, False)
    }
    # clipped: V_old + clip(1 - V_old, +-0.2) = [0.3, 0.1]; max((V - R)^2, (that - R)^2) =
    # max([0, 1], [0.49, 0.01]) -> 0.5 * (0.49 + 1) / 2; unclipped: 0.5 * (0 + 1) / 2
    np.testing.assert_allclose(losses[True], 0.3725, rtol=1e-6)
    np.testing.assert_allclose(losses[False], 0.25, rtol=1e-6)


def test_squash_tanh_entropy_estimates_the_entropy_of_tanh_u():
    # Brax PPO's one-sample estimate, averaged over many samples, against the entropy of
    # y = tanh(u), u ~ N(mu, sigma), by quadrature of its density N(atanh y; mu, sigma) / (1 - y^2)
    def tanh_entropy(mu, sigma):
        def integrand(y):
            density = stats.norm.pdf(np.arctanh(y), mu, sigma) / (1 - y * y)
            return -density * np.log(density) if density > 0 else 0.0

        return integrate.quad(integrand, -1 + 1e-12, 1 - 1e-12, limit=200)[0]

    cfg = dataclasses.replace(CFG, squash="tanh")
    mean, std = jnp.array([[0.3, -1.5]]), jnp.array([[0.5, 1.0]])
    keys = jax.random.split(jax.random.PRNGKey(0), 1_000_000)
    estimates = jax.vmap(lambda key: R.policy_entropy(mean, std, key, cfg))(keys)
    np.testing.assert_allclose(
        estimates.mean(), tanh_entropy(0.3, 0.5) + tanh_entropy(-1.5, 1.0), atol=6e-3
    )  # 4 standard errors of the mean (1.6e-3)
    gaussian = 1 + np.log(2 * np.pi) + np.log(0.5)  # two dims: 2 (0.5 + 0.5 log 2 pi) + log sigmas
    assert abs(float(estimates.mean()) - gaussian) > 0.3  # the squash is what the test sees
    np.testing.assert_allclose(R.policy_entropy(mean, std, keys[0], CFG), [gaussian], rtol=1e-6)


def test_to_action_clips_by_default_and_squashes_with_squash_tanh():
    u = jnp.array([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_allclose(R.to_action(u, CFG), [-1.0, -0.5, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(
        R.to_action(u, dataclasses.replace(CFG, squash="tanh")), np.tanh(u), rtol=1e-6
    )


# CartpoleSwingup, 8 envs x 8 steps, a 5-step time limit (every env truncates mid-rollout),
# lambda 0 and raw rewards (so each return is r + gamma V(next)), a floor std of 1e-6.
ROLLOUT = R.Config(
    task="CartpoleSwingup",
    num_envs=8,
    num_eval_envs=2,
    unroll_length=8,
    num_minibatches=2,
    accumulate=1,
    update_epochs=1,
    hidden=4,
    episode_length=5,
    gae_lambda=0.0,
    normalize_rewards=False,
    zeta=0.2,
    min_std=1e-6,
    eval_every=64,
    total_steps=64,
)


@pytest.fixture(scope="module", params=["rollout", "update"])
def rollout_trainer(request):
    """(trainer, jitted collect, runner after one warm-up collect, so the obs statistics
    are not the identity)."""
    # update mode also scales the rewards (--reward-scale) and squashes the actions (--squash
    # tanh), which the bootstrap test's replay checks
    scale, squash = {"rollout": (1.0, "clip"), "update": (10.0, "tanh")}[request.param]
    trainer = R.make_train(
        dataclasses.replace(ROLLOUT, perturb=request.param, reward_scale=scale, squash=squash)
    )
    collect = jax.jit(trainer.collect)
    runner, _, _ = collect(jax.jit(trainer.init)(jax.random.PRNGKey(0)))  # eager MJX: minutes
    assert float(runner.obs_stats.count) == 64
    return trainer, collect, runner


def constant_policy(params, cfg, mean, raw_std):
    """The runner's actor with every coefficient zero: it outputs its last bias everywhere."""
    actor = jax.tree_util.tree_map(jnp.zeros_like, params["actor"])
    actor["layer2"]["bias"] = jnp.array([mean, raw_std])
    return {**params, "actor": actor}


def test_rollout_samples_around_mu_plus_z_and_stores_the_unperturbed_log_prob(rollout_trainer):
    trainer, collect, runner = rollout_trainer
    cfg = trainer.cfg
    mu, std = 0.3, 1e-6  # raw std -30: sigmoid(-30) ~ 1e-13, so std is the floor
    runner = runner._replace(params=constant_policy(runner.params, cfg, mu, -30.0))
    _, batch, _ = collect(runner)
    shift = np.asarray(batch.action)[:, 0] - mu
    if cfg.perturb == "rollout":  # z ~ U(-zeta, zeta) moved the mean; the noise is 1e-6
        assert np.abs(shift).max() <= cfg.zeta + 1e-5
        assert shift.min() < -0.8 * cfg.zeta and shift.max() > 0.8 * cfg.zeta
        assert abs(shift.mean()) < 0.25 * cfg.zeta
    else:  # update mode: the rollout is the unperturbed N(mu, sigma)
        assert np.abs(shift).max() < 1e-5
    expected = -0.5 * (shift / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(batch.logp_old, expected, rtol=1e-5)


def test_first_minibatch_of_a_fresh_batch_has_ratio_one(rollout_trainer):
    # The stored log-prob and the one the loss recomputes must agree exactly (the same obs
    # statistics, the same unperturbed distribution); in update mode the loss draws z, so it
    # is checked with zeta 0.
    trainer, collect, runner = rollout_trainer
    _, batch, _ = collect(runner)
    first = jax.tree_util.tree_map(lambda x: x[: trainer.cfg.batch_size // 2], batch)
    cfg = dataclasses.replace(trainer.cfg, zeta=0.0)
    mean, std = R.policy_mean_std(runner.params["actor"], first.obs, cfg)
    np.testing.assert_allclose(
        R.gaussian_log_prob(first.action, mean, std), first.logp_old, rtol=1e-5, atol=1e-5
    )
    _, metrics = R.rpo_loss(runner.params, first, jax.random.PRNGKey(1), cfg)
    assert abs(float(metrics["approx_kl"])) < 1e-6 and float(metrics["clip_fraction"]) == 0.0


def test_target_kl_leaves_the_batch_after_the_epoch_that_passed_it(rollout_trainer):
    trainer, collect, runner = rollout_trainer
    _, batch, _ = collect(runner)

    def learn(epochs, target_kl):
        cfg = dataclasses.replace(
            trainer.cfg, update_epochs=epochs, target_kl=target_kl, learning_rate=1e-2
        )
        return jax.jit(R.make_train(cfg).learn)(
            runner.params, runner.opt_state, batch, jax.random.PRNGKey(2)
        )

    off, unreached, passed = learn(3, 0.0), learn(3, 1e9), learn(3, 1e-9)
    # Off and a target never reached: the same steps from two compiled programs (the early
    # stop's selects are in one only), so equal to rounding; a skipped or extra epoch moves
    # the parameters by ~lr = 1e-2.
    chex.assert_trees_all_close(off[:2], unreached[:2], rtol=1e-5, atol=1e-6)
    assert float(off[2]["epochs_run"]) == float(unreached[2]["epochs_run"]) == 3
    assert int(off[1].count) == 3 * ROLLOUT.num_minibatches
    # The first epoch's last minibatch already moved the policy: one epoch's AdamW steps, then
    # nothing (split's first key does not depend on the count, so it is the same epoch).
    assert float(passed[2]["epochs_run"]) == 1 and int(passed[1].count) == ROLLOUT.num_minibatches
    chex.assert_trees_all_close(passed[:2], learn(1, 0.0)[:2], rtol=1e-5, atol=1e-6)


def test_learn_logs_the_kl_after_the_first_and_last_epoch_and_each_networks_gradient(
    rollout_trainer,
):
    trainer, collect, runner = rollout_trainer
    _, batch, _ = collect(runner)

    def learn(learning_rate, epochs, minibatches=ROLLOUT.num_minibatches):
        cfg = dataclasses.replace(
            trainer.cfg,
            update_epochs=epochs,
            learning_rate=learning_rate,
            max_grad_norm=0.0,
            num_minibatches=minibatches,
        )
        return jax.jit(R.make_train(cfg).learn)(
            runner.params, runner.opt_state, batch, jax.random.PRNGKey(2)
        )

    params, _, metrics = learn(1e-2, 3)
    mean, std = R.policy_mean_std(params["actor"], batch.obs, trainer.cfg)
    log_ratio = R.gaussian_log_prob(batch.action, mean, std) - batch.logp_old
    last = np.mean(np.expm1(log_ratio) - log_ratio)  # the final policy against the rollout's
    np.testing.assert_allclose(metrics["kl_last_epoch"], last, rtol=1e-4, atol=1e-9)
    assert float(metrics["kl_last_epoch"]) > 0 and float(metrics["kl_first_epoch"]) > 0
    assert "kl_unperturbed" not in metrics
    # with the whole batch as one minibatch the first pass's KL is measured on all of it
    whole = learn(1e-2, 3, minibatches=1)[2]
    np.testing.assert_allclose(
        whole["kl_first_epoch"], learn(1e-2, 1, minibatches=1)[2]["kl_last_epoch"], rtol=1e-4
    )
    assert float(learn(0.0, 3)[2]["kl_last_epoch"]) < 1e-6  # nothing moved (rounding: ~1e-9)
    # the policy's and the value's gradients are the two parts of the global norm (no clip;
    # one AdamW step, as a mean over steps would not keep the identity)
    one_step = learn(1e-2, 1, minibatches=1)[2]
    np.testing.assert_allclose(
        np.hypot(one_step["grad_norm_policy"], one_step["grad_norm_value"]),
        one_step["grad_norm"],
        rtol=1e-5,
    )
    assert float(one_step["grad_norm_policy"]) > 0 and float(one_step["grad_norm_value"]) > 0
    chex.assert_shape([metrics["std"], metrics["std_push"]], [(1,), (1,)])


def test_std_push_is_the_losss_slope_in_a_shared_log_std_shift_and_the_bonus_gives_ent_coef():
    cfg = dataclasses.replace(CFG, zeta=0.0, ent_coef=0.01, norm="none")
    params = {
        "actor": R.init_network(jax.random.PRNGKey(0), 2, 4, 3, cfg),
        "critic": R.init_network(jax.random.PRNGKey(1), 2, 1, 3, cfg),
    }
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    batch = R.Batch(
        obs=jax.random.normal(keys[0], (16, 2)),
        action=jax.random.normal(keys[1], (16, 2)),
        logp_old=jax.random.normal(keys[2], (16,)) - 2.0,
        value_old=jnp.zeros(16),
        advantage=jax.random.normal(keys[3], (16,)),
        ret=jnp.zeros(16),
    )
    zeros = jnp.zeros((16, 2))

    def loss_at(probe, cfg=cfg, batch=batch):
        return R.rpo_loss(params, batch, jax.random.PRNGKey(3), cfg, probe)[0]

    at_policy = jax.grad(loss_at)({"mean": zeros, "log_std": zeros})
    metrics = R.policy_output_metrics(at_policy)
    for a in range(2):  # central differences of the loss in one dimension's shared shift
        shift = jnp.zeros((16, 2)).at[:, a].set(1e-2)
        slope = (
            loss_at({"mean": zeros, "log_std": shift}) - loss_at({"mean": zeros, "log_std": -shift})
        ) / 2e-2
        np.testing.assert_allclose(metrics["std_push"][a], -slope, rtol=1e-2, atol=1e-5)
    assert 0 < float(metrics["std_grad_share"]) < 1
    # no advantage to follow: only the entropy bonus, which raises each log-std by ent_coef
    flat = batch._replace(advantage=jnp.ones(16))
    bonus = R.policy_output_metrics(
        jax.grad(lambda p: loss_at(p, batch=flat))({"mean": zeros, "log_std": zeros})
    )
    np.testing.assert_allclose(bonus["std_push"], [0.01, 0.01], rtol=1e-5)
    np.testing.assert_allclose(bonus["std_grad_share"], 1.0, rtol=1e-6)


def test_a_truncated_step_bootstraps_from_the_final_obs_not_the_reset_obs(rollout_trainer):
    trainer, collect, runner = rollout_trainer
    cfg, env = trainer.cfg, trainer.env
    critic = jax.tree_util.tree_map(lambda x: 30 * x, runner.params["critic"])  # V of O(1)
    runner = runner._replace(params={**runner.params, "critic": critic})
    _, batch, _ = collect(runner)
    T, N = cfg.unroll_length, cfg.num_envs
    actions = np.asarray(batch.action).reshape(T, N, -1)
    # Replay the rollout's env steps (deterministic given state and action) with the actions
    # that --squash makes of the stored samples.
    step = jax.jit(env.step)
    state, outs = jax.jit(env.refill)(runner.env_state), []  # as collect: fresh starts
    for t in range(T):
        state, out = step(state, R.to_action(actions[t], cfg))
        outs.append(jax.device_get(out))
    other = dataclasses.replace(cfg, squash={"clip": "tanh", "tanh": "clip"}[cfg.squash])
    assert np.abs(R.to_action(actions, cfg) - R.to_action(actions, other)).max() > 1e-2

    def value(obs):
        return np.asarray(R.value_fn(critic, common.normalize_obs(runner.obs_stats, obs), cfg))

    reward = cfg.reward_scale * np.stack([o.reward for o in outs])
    truncated = np.stack([o.truncated for o in outs])
    assert truncated.sum() >= N and not np.stack([o.terminated for o in outs]).any()
    from_final = reward + cfg.gamma * np.stack([value(o.final_obs) for o in outs])
    from_reset = reward + cfg.gamma * np.stack([value(o.obs) for o in outs])
    returns = np.asarray(batch.ret).reshape(T, N)
    np.testing.assert_allclose(returns, from_final, rtol=1e-4, atol=1e-4)
    assert np.abs(from_reset - from_final)[truncated].min() > 1e-2, "the test must tell them apart"


CORE = [
    "network_sizes",
    "choose_hidden",
    "policy_mean_std",
    "value_fn",
    "gaussian_log_prob",
    "to_action",
    "policy_entropy",
    "rpo_noise",
    "gae_advantages",
    "clipped_policy_loss",
    "clipped_value_loss",
    "Batch",
    "rpo_loss",
    "AdamState",
    "adamw_init",
    "adamw_update",
    "param_groups",
    "clip_by_global_norm",
    "clip_gradients",
    "global_norm",
    "approx_kl",
    "policy_output_metrics",
    "RunnerState",
    "Transition",
    "Trainer",
    "make_train",
    "main",
]


@pytest.mark.parametrize("module", [rpo_kan, rpo_sinekan, rpo_mlp])
def test_rpo_core_source_is_identical_to_rpo_trukan(module):
    for name in CORE:
        assert inspect.getsource(getattr(module, name)) == inspect.getsource(
            getattr(rpo_trukan, name)
        ), name
    assert module.TASK_DEFAULTS == rpo_trukan.TASK_DEFAULTS
    assert module.CORE_PRESETS == rpo_trukan.CORE_PRESETS  # the same core presets in every file


def _shared_flags(module):
    network_flags = {
        "order",
        "num_knots",
        "knot_low",
        "knot_high",
        "learnable_knots",
        "knots",
        "slow_lr_scale",
        "layer_norm",
        "norm",
        "grid",
        "grid_low",
        "grid_high",
        "activation",
        "widths",
        "head_scale",
        "amplitude_init",
        "coef_init",
        "freq_init",
    }
    return {
        f.name: f.default for f in dataclasses.fields(module.Config) if f.name not in network_flags
    }


@pytest.mark.parametrize("module", [rpo_kan, rpo_sinekan, rpo_mlp])
def test_every_rpo_flag_and_default_matches_rpo_trukan(module):
    assert _shared_flags(module) == _shared_flags(rpo_trukan)
    assert not hasattr(module.Config(), "learnable_knots")


@pytest.mark.parametrize("module", [rpo_trukan, rpo_mlp])
def test_a_preset_sets_its_flags_and_an_explicit_flag_wins(module):
    paper, given, _, _ = common.parse_args(module.Config, ["--task", "walk"], "", module.PRESETS)
    assert paper == module.Config(task="walk") and given == {"task": "walk"}
    for name, values in module.PRESETS.items():
        cfg, _, _, _ = common.parse_args(module.Config, ["--preset", name], "", module.PRESETS)
        assert cfg.preset == name
        assert {k: getattr(cfg, k) for k in values} == values
        unset = {f.name for f in dataclasses.fields(cfg)} - set(values) - {"preset"}
        assert all(getattr(cfg, k) == getattr(module.Config(), k) for k in unset)
    brax = module.PRESETS["brax"]
    assert brax["gamma"] != 0.97 and brax["normalize_rewards"] is False
    cfg, given, _, _ = common.parse_args(
        module.Config,
        ["--gamma", "0.97", "--preset", "brax", "--normalize-rewards"],
        "",
        module.PRESETS,
    )
    assert cfg.gamma == 0.97 and cfg.normalize_rewards  # explicit, before or after --preset
    assert cfg.unroll_length == brax["unroll_length"]
    assert set(given) == {"gamma", "preset", "normalize_rewards"}


@pytest.mark.parametrize("std_param", ["sigmoid", "softplus"])
def test_std_param_maps_the_raw_output_to_a_bounded_or_a_floored_std(std_param):
    cfg = dataclasses.replace(CFG, norm="none", std_param=std_param, min_std=0.01, max_std=0.5)
    raw = np.array([-30.0, 0.0, 30.0], np.float32)
    actor = constant_actor(cfg, 0.0, 0.0)
    stds = []
    for value in raw:
        actor["layer2"]["bias"] = jnp.array([0.0, value])
        stds.append(float(R.policy_mean_std(actor, jnp.zeros((1, 2)), cfg)[1][0, 0]))
    if std_param == "sigmoid":  # between the bounds, at their middle for a raw 0
        np.testing.assert_allclose(stds, [0.01, 0.255, 0.5], rtol=1e-5)
    else:  # the floor plus softplus: past max_std with nothing to stop it
        np.testing.assert_allclose(stds, [0.01, 0.01 + np.log(2), 30.01], rtol=1e-5)


@pytest.mark.parametrize("module", [rpo_trukan, rpo_mlp])
def test_the_std_is_floored_at_zeta_with_rollout_where_the_raw_output_would_take_it_lower(module):
    cfg = module.Config(task="walk", perturb="rollout").resolved()
    assert cfg.min_std == cfg.zeta == 0.1  # walk's zeta
    actor = module.init_network(jax.random.PRNGKey(0), 3, 4, 8, cfg)
    last = f"layer{len(actor) - 1}"
    actor[last]["bias"] = actor[last]["bias"].at[2:].set(-30.0)  # raw std far below the floor
    std = module.policy_mean_std(actor, jax.random.normal(jax.random.PRNGKey(1), (64, 3)), cfg)[1]
    assert float(std.min()) >= 0.1 - 1e-6
    # the floor is 1e-3 where z does not score the rollout's actions, or where zeta is below it;
    # an explicit --min-std wins
    assert module.Config(task="walk", perturb="update").resolved().min_std == 1e-3
    assert module.Config(task="stand", perturb="rollout", zeta=0.0).resolved().min_std == 1e-3
    assert module.Config(task="run", perturb="rollout", min_std=0.05).resolved().min_std == 0.05


def test_no_normalize_advantages_feeds_the_surrogate_the_raw_advantages():
    cfg = dataclasses.replace(CFG, zeta=0.0, norm="none", normalize_advantages=False)
    actor = constant_actor(cfg, 0.0, 0.0)
    critic = jax.tree_util.tree_map(
        jnp.zeros_like, R.init_network(jax.random.PRNGKey(1), 2, 1, 3, cfg)
    )
    sigma = 1e-3 + (1 - 1e-3) * 0.5
    logp_old = -np.log(sigma) - 0.5 * np.log(2 * np.pi)  # action at the mean: ratio 1
    batch = R.Batch(
        obs=jnp.zeros((2, 2)),
        action=jnp.zeros((2, 1)),
        logp_old=jnp.full(2, logp_old),
        value_old=jnp.zeros(2),
        advantage=jnp.array([1.0, 3.0]),
        ret=jnp.zeros(2),
    )
    params = {"actor": actor, "critic": critic}
    raw = R.rpo_loss(params, batch, jax.random.PRNGKey(0), cfg)[1]["policy_loss"]
    normed_cfg = dataclasses.replace(cfg, normalize_advantages=True)
    normed = R.rpo_loss(params, batch, jax.random.PRNGKey(0), normed_cfg)[1]["policy_loss"]
    np.testing.assert_allclose(raw, -2.0, rtol=1e-5)  # -mean(1 x [1, 3])
    np.testing.assert_allclose(normed, 0.0, atol=1e-6)  # -mean([-1, 1])


def test_tanh_mean_keeps_the_policy_mean_inside_the_action_range():
    # --tanh-mean (tuned): the mean is tanh of the network's output, so it cannot drift past
    # the clip at +-1, where the env sees one action whatever the mean does; the std is as before.
    cfg = rpo_mlp.Config(task="walk", hidden=8).resolved()
    actor = rpo_mlp.init_network(jax.random.PRNGKey(0), 6, 4, 8, cfg)
    actor["layer2"]["weight"] = actor["layer2"]["weight"] * 1000.0  # outputs far past +-1
    obs = jax.random.normal(jax.random.PRNGKey(1), (32, 6))
    free_mean, free_std = rpo_mlp.policy_mean_std(actor, obs, cfg)
    mean, std = rpo_mlp.policy_mean_std(actor, obs, dataclasses.replace(cfg, tanh_mean=True))
    assert float(jnp.abs(free_mean).max()) > 3 and float(jnp.abs(mean).max()) <= 1
    chex.assert_trees_all_close((mean, std), (jnp.tanh(free_mean), free_std), rtol=1e-6)
    assert not cfg.tanh_mean and "tanh_mean" not in rpo_mlp.PRESETS["brax"]  # paper, parity
    # tuned sets it for the KANs; the MLP keeps its unbounded mean (tuning.md: it loses seeds)
    assert all(m.PRESETS["tuned"]["tanh_mean"] for m in (rpo_trukan, rpo_kan, rpo_sinekan))
    assert rpo_mlp.PRESETS["tuned"]["tanh_mean"] is False


def test_help_lists_every_presets_flags(capsys):
    with pytest.raises(SystemExit):
        rpo_trukan.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name, values in rpo_trukan.PRESETS.items():
        assert f"{name}: " in text
        for key in values:
            assert key.replace("_", "-") in text.replace("- ", "-"), key


def test_config_json_records_the_preset_and_the_flags_it_set(tmp_path):
    cfg, _, _, _ = common.parse_args(
        rpo_mlp.Config,
        [
            "--preset",
            "brax",
            "--task",
            "CartpoleBalance",
            "--num-envs",
            "8",
            "--num-eval-envs",
            "2",
        ],
        "",
        rpo_mlp.PRESETS,
    )
    config = common.run_config(rpo_mlp.make_train(cfg))  # builds the envs, compiles nothing
    assert config["preset"] == "brax" and config["preset_flags"] == rpo_mlp.PRESETS["brax"]
    assert {k: config[k] for k in rpo_mlp.PRESETS["brax"]} == rpo_mlp.PRESETS["brax"]
