"""rpo_trukan.py: TruKAN layer, RPO core pieces against independent references, end to end."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import integrate, stats
from scipy.interpolate import make_lsq_spline

import common
import rpo_trukan as R

CFG = R.Config(task="stand").resolved()


def numpy_trukan_edge(x, knots, order):
    """phi basis of one edge by the formula, term by term."""
    terms = [x**d for d in range(order + 1)]
    terms += [np.maximum(x - t, 0.0) ** order for t in knots]
    return np.stack(terms, -1)


def test_basis_matches_a_direct_numpy_evaluation_shared_and_per_output():
    rng = np.random.default_rng(0)
    x = rng.uniform(-2, 2, (7, 3)).astype(np.float32)
    shared = np.sort(rng.uniform(-1, 1, (3, 5)), -1).astype(np.float32)
    basis = np.asarray(R.trukan_basis(jnp.asarray(x), jnp.asarray(shared), 3))
    chex.assert_shape(basis, (7, 3, 9))
    for i in range(3):
        np.testing.assert_allclose(
            basis[:, i], numpy_trukan_edge(x[:, i], shared[i], 3), rtol=1e-5, atol=1e-6
        )
    per_output = np.sort(rng.uniform(-1, 1, (3, 4, 5)), -1).astype(np.float32)
    basis = np.asarray(R.trukan_basis(jnp.asarray(x), jnp.asarray(per_output), 3))
    chex.assert_shape(basis, (7, 3, 4, 9))
    for i in range(3):
        for o in range(4):
            np.testing.assert_allclose(
                basis[:, i, o],
                numpy_trukan_edge(x[:, i], per_output[i, o], 3),
                rtol=1e-5,
                atol=1e-6,
            )


def test_truncated_power_basis_spans_the_cubic_b_spline_space():
    # Least-squares fits of a smooth target with the two bases agree (same function space).
    x = np.linspace(-1, 1, 400)
    y = np.sin(3 * x) + 0.5 * np.cos(7 * x) + x**2
    interior = np.linspace(-1, 1, 7)[1:-1]
    with jax.enable_x64(True):
        design = np.asarray(R.trukan_basis(jnp.asarray(x[:, None]), jnp.asarray(interior[None]), 3))
    design = design[:, 0, :]
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    ours = design @ coef
    full_knots = np.concatenate([[-1.0] * 4, interior, [1.0] * 4])
    reference = make_lsq_spline(x, y, full_knots, k=3)(x)
    assert np.linalg.norm(ours - reference) / np.linalg.norm(reference) < 1e-6


def test_fixed_knots_are_the_interior_points_and_learnable_knots_start_there():
    np.testing.assert_allclose(R.fixed_knots(CFG), np.linspace(-1, 1, 7)[1:-1], atol=1e-7)
    learn = dataclasses.replace(CFG, learnable_knots=True)
    layer = R.init_layer(jax.random.PRNGKey(0), 4, 3, learn, norm=True)
    chex.assert_trees_all_close(
        R.layer_knots(layer, learn), jnp.broadcast_to(R.fixed_knots(CFG), (4, 5)), atol=1e-6
    )


@pytest.mark.parametrize("knots", ["shared", "per-output"])
def test_learnable_knots_stay_increasing_inside_the_range_when_pushed_together(knots):
    cfg = dataclasses.replace(CFG, learnable_knots=True, knots=knots, learning_rate=0.1)
    layer = R.init_layer(jax.random.PRNGKey(1), 4, 3, cfg, norm=True)
    expected = (4, 6) if knots == "shared" else (4, 3, 6)
    chex.assert_shape(layer["knot_logits"], expected)
    centres = jnp.linspace(-0.2, 0.2, 4).reshape((4,) + (1,) * (len(expected) - 1))
    target = jnp.broadcast_to(centres, expected[:-1] + (1,))

    def squeeze_together(logits):  # every knot of an edge pulled onto one point
        return ((R.knots_from_logits(logits, cfg) - target) ** 2).sum()

    logits, state = layer["knot_logits"], R.adamw_init(layer["knot_logits"])
    start_spread = None
    for _ in range(200):
        grads = jax.grad(squeeze_together)(logits)
        logits, state = R.adamw_update(grads, state, logits, 0.1 * cfg.slow_lr_scale, 1.0, cfg)
        knots_now = R.knots_from_logits(logits, cfg)
        assert bool((jnp.diff(knots_now, axis=-1) > 0).all()), "knots must stay strictly increasing"
        assert bool((knots_now > cfg.knot_low).all() and (knots_now < cfg.knot_high).all())
        spread = float((knots_now[..., -1] - knots_now[..., 0]).mean())
        start_spread = start_spread or spread
    assert spread < 0.5 * start_spread, "the loss should have moved the knots together"


@pytest.mark.parametrize("knots", ["shared", "per-output"])
def test_layer_output_shapes_and_edge_formula(knots):
    cfg = dataclasses.replace(CFG, knots=knots, norm="none")
    layer = R.init_layer(jax.random.PRNGKey(2), 3, 2, cfg, norm=False)
    layer = {**layer, "bias": jnp.array([0.5, -1.0])}
    x = jax.random.normal(jax.random.PRNGKey(3), (5, 3))
    y = R.apply_layer(layer, x, cfg)
    chex.assert_shape(y, (5, 2))
    knots_np = np.asarray(R.layer_knots(layer, cfg))
    coef = np.asarray(layer["coef"])
    expected = np.zeros((5, 2))
    for o in range(2):
        for i in range(3):
            edge_knots = knots_np[i] if knots == "shared" else knots_np[i, o]
            expected[:, o] += numpy_trukan_edge(np.asarray(x[:, i]), edge_knots, 3) @ coef[i, o]
    np.testing.assert_allclose(y, expected + np.array([0.5, -1.0]), rtol=1e-5, atol=1e-6)


def test_layer_norm_and_tanh_keep_huge_inputs_finite_where_the_powers_overflow_without():
    x = 1e4 * jax.random.normal(jax.random.PRNGKey(5), (16, 67))
    for norm in ("layernorm", "tanh", "none"):
        cfg = dataclasses.replace(CFG, learnable_knots=True, knots="per-output", norm=norm)
        params = R.init_network(jax.random.PRNGKey(4), 67, 42, 39, cfg)
        out, grads = jax.value_and_grad(lambda p: R.apply_network(p, x, cfg).sum())(params)
        finite = all(
            bool(jnp.isfinite(leaf).all()) for leaf in jax.tree_util.tree_leaves((out, grads))
        )
        assert finite == (norm != "none"), norm  # x^3 cubed again by the next layer: inf


def test_fan_in_coef_init_lets_the_hidden_layers_see_the_input_and_head_scale_the_actions():
    """The TruKAN code's N(0, 0.01^2) leaves the second hidden layer almost constant over
    standard-normal inputs; N(0, 1 / (fan_in (k+1+K))) gives it an MLP's spread or more."""
    key, x = jax.random.PRNGKey(4), jax.random.normal(jax.random.PRNGKey(5), (1024, 4))
    tanh = dataclasses.replace(CFG, norm="tanh")
    fan_in = dataclasses.replace(tanh, coef_init="fan-in")
    headed = dataclasses.replace(fan_in, head_scale=0.01)
    code, scaled, small = (R.init_network(key, 4, 4, 63, cfg) for cfg in (tanh, fan_in, headed))

    def hidden_spread(params, cfg):
        h = x
        for i in range(2):
            h = R.apply_layer(params[f"layer{i}"], h, cfg)
        return float(h.std(0).mean())

    assert hidden_spread(code, tanh) < 0.01 and 0.05 < hidden_spread(scaled, fan_in) < 1.0
    for i, fan_in_i in enumerate([4, 63, 63]):
        np.testing.assert_allclose(
            scaled[f"layer{i}"]["coef"],
            code[f"layer{i}"]["coef"] / 1e-2 / (fan_in_i * (CFG.order + 1 + CFG.num_knots)) ** 0.5,
            rtol=1e-6,
        )
        head = 0.01 if i == 2 else 1.0  # only the actor's output layer
        np.testing.assert_allclose(
            small[f"layer{i}"]["coef"], head * scaled[f"layer{i}"]["coef"], rtol=1e-6
        )
    critic = R.init_network(key, 4, 1, 63, headed)  # one output: the critic keeps its scale
    chex.assert_trees_all_close(
        critic["layer2"]["coef"], R.init_network(key, 4, 1, 63, fan_in)["layer2"]["coef"], rtol=1e-6
    )


@pytest.mark.parametrize(
    "norm, layer_norms",
    [
        ("layernorm", [True, True, True]),
        ("layernorm-hidden", [False, True, True]),
        ("tanh", [False, False, False]),
    ],
)
def test_only_a_layer_norm_before_the_first_layer_hides_the_observations_scale(norm, layer_norms):
    # A LayerNorm over the observation's few features makes the policy blind to its scale:
    # on PointMass, how far the mass is from the target (docs/tuning.md).
    x = jax.random.normal(jax.random.PRNGKey(6), (8, 4))
    cfg = dataclasses.replace(CFG, norm=norm)
    params = R.init_network(jax.random.PRNGKey(7), 4, 2, 6, cfg)
    assert [("ln_scale" in params[f"layer{i}"]) for i in range(3)] == layer_norms
    near, far = R.apply_network(params, x, cfg), R.apply_network(params, 3 * x, cfg)
    assert np.allclose(near, far, atol=1e-5) == (norm == "layernorm")


def test_parameter_counts_fit_the_paper_budgets_at_width_39_fixed_and_learnable():
    # the trainer reads the humanoid's sizes from its env (built, nothing compiled)
    trainer = R.make_train(R.Config(task="stand", num_envs=8, num_eval_envs=2))
    assert (trainer.env.obs_size, trainer.env.action_size, trainer.hidden) == (67, 21, 39)
    assert trainer.model == "TruKAN-Fixed"
    assert trainer.sizes["policy_params"] == R.network_sizes(67, 21, 39, CFG)[0]
    hidden = R.choose_hidden(67, 21, CFG)
    policy, value = R.network_sizes(67, 21, hidden, CFG)
    assert hidden == 39
    assert 48_000 <= policy <= 53_000 and 36_000 <= value <= 40_000
    learn = dataclasses.replace(CFG, learnable_knots=True)
    assert R.choose_hidden(67, 21, learn) == 39  # the knots come on top of the same width
    assert R.network_sizes(67, 21, 39, learn, knots=False) == (policy, value)
    assert R.network_sizes(67, 21, 39, learn)[0] - policy == 6 * (
        67 + 39 + 39
    )  # K + 1 logits per input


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
        grads = jax.tree_util.tree_map(
            lambda p: jax.random.normal(jax.random.PRNGKey(100 + step), p.shape), params
        )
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


def test_obs_stats_merge_matches_numpy_mean_and_variance():
    rng = np.random.default_rng(9)
    chunks = [rng.normal(3.0, 2.0, (n, 4)).astype(np.float32) for n in (5, 17, 40)]
    stats = common.init_obs_stats(4)
    for chunk in chunks:
        stats = common.update_obs_stats(stats, jnp.asarray(chunk))
    everything = np.concatenate(chunks)
    np.testing.assert_allclose(stats.mean, everything.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2 / stats.count, everything.var(0), rtol=1e-4)
    normalized = common.normalize_obs(stats, jnp.asarray(everything))
    np.testing.assert_allclose(normalized.mean(0), 0.0, atol=1e-4)


def test_learns_cartpole_swingup_far_above_its_untrained_and_a_random_policy(tmp_path):
    # Measured on the CPU at --preset tuned (d8f89dc, with its --tanh-mean), 64 envs, hidden
    # 16: the untrained policy scores 0.4 (--head-scale 0.01: its actions start near 0),
    # uniform random actions about 25 (64 episodes: 25.2 +- 18.3), and this run (seed 0) 189
    # after 61,440 steps and 229 after 122,880 (seeds 0-2 in one three-seed program: 166, 259
    # and 34, so at this size a seed can stay low: the test keeps seed 0). The paper's schedule is no
    # test of learning at a test's size: this test's run before (256 envs, 401,408 steps,
    # 4 epochs) scored 166.1 untrained and 106.3 at its end, above twice random all along.
    cfg = R.Config(
        **{
            **R.PRESETS["tuned"],
            "task": "CartpoleSwingup",
            "num_envs": 64,
            "num_eval_envs": 16,
            "hidden": 16,
            "eval_every": 61_440,
            "total_steps": 2 * 61_440,
        },
        run_dir=str(tmp_path / "run"),
    )
    _, run_dir = common.train(R.make_train(cfg))
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    untrained, trained = records[0]["eval_return_mean"], records[-1]["eval_return_mean"]
    env = common.make_env("CartpoleSwingup", num_envs=64)
    random_policy = lambda _, obs, key: jax.random.uniform(  # noqa: E731
        key, (obs.shape[0], 1), minval=-1.0, maxval=1.0
    )
    random_return = float(
        common.make_evaluator(env, random_policy)(None, jax.random.PRNGKey(0))["eval_return_mean"]
    )
    assert 10 < random_return < 40
    assert trained > 4 * max(random_return, untrained), (untrained, trained, random_return)


# --- The rollout path: what collect() stores is what the losses read ----------------------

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
    value = lambda obs: np.asarray(
        R.value_fn(critic, common.normalize_obs(runner.obs_stats, obs), cfg)
    )  # noqa: E731
    reward = cfg.reward_scale * np.stack([o.reward for o in outs])
    truncated = np.stack([o.truncated for o in outs])
    assert truncated.sum() >= N and not np.stack([o.terminated for o in outs]).any()
    from_final = reward + cfg.gamma * np.stack([value(o.final_obs) for o in outs])
    from_reset = reward + cfg.gamma * np.stack([value(o.obs) for o in outs])
    returns = np.asarray(batch.ret).reshape(T, N)
    np.testing.assert_allclose(returns, from_final, rtol=1e-4, atol=1e-4)
    assert np.abs(from_reset - from_final)[truncated].min() > 1e-2, "the test must tell them apart"


def numpy_normalize_rewards(rollouts, dones, gamma):
    """CleanRL's NormalizeReward, per env: the discounted return G = gamma G + r restarts
    after an episode's last step; rewards are divided by the std of every G seen so far
    (here the statistics take a whole rollout at a time)."""
    running = np.zeros(rollouts[0].shape[1])
    seen, scaled = [], []
    for rewards, done in zip(rollouts, dones):
        for t in range(len(rewards)):
            running = gamma * running + rewards[t]
            seen.append(running.copy())
            running = np.where(done[t], 0.0, running)
        scaled.append(rewards / np.sqrt(np.var(np.concatenate(seen)) + 1e-8))
    return scaled, running


def test_scale_rewards_matches_a_numpy_loop_over_episodes_ending_mid_rollout():
    rng = np.random.default_rng(11)
    rollouts = [rng.uniform(0, 1, (6, 4)).astype(np.float32) for _ in range(3)]
    dones = [rng.random((6, 4)) < 0.25 for _ in range(3)]
    assert any(d[1:-1].any() for d in dones)
    stats, discounted, ours = common.init_obs_stats(1), jnp.zeros(4), []
    for rewards, done in zip(rollouts, dones):
        stats, discounted, scaled = common.scale_rewards(
            stats, discounted, jnp.asarray(rewards), jnp.asarray(done), 0.97
        )
        ours.append(scaled)
    expected, running = numpy_normalize_rewards(rollouts, dones, 0.97)
    for a, b in zip(ours, expected):
        np.testing.assert_allclose(a, b, rtol=1e-4)
    np.testing.assert_allclose(discounted, running, rtol=1e-5)


def test_a_short_learnable_knots_run_moves_the_knots_and_keeps_them_increasing(trukan_run):
    cfg, runner = trukan_run[:2]
    for net in ("actor", "critic"):
        for name, layer in runner.params[net].items():
            fan_in, fan_out = layer["coef"].shape[1:3]  # (seeds, in, out, basis)
            start = R.layer_knots(
                R.init_layer(jax.random.PRNGKey(0), fan_in, fan_out, cfg, True), cfg
            )
            moved = jax.vmap(lambda one: R.layer_knots(one, cfg))(layer)[0]
            chex.assert_trees_all_close(
                start, jnp.broadcast_to(R.fixed_knots(cfg), start.shape), atol=1e-6
            )
            assert float(jnp.abs(moved - start).max()) > 1e-5, (net, name)
            assert bool((jnp.diff(moved, axis=-1) > 0).all()), (net, name)
            assert bool((moved > cfg.knot_low).all() and (moved < cfg.knot_high).all())
