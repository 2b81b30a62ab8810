"""rpo_trukan.py's network: the TruKAN layer and its knots against numpy and scipy, its
init, its budget, and a short run that learns (the RPO core is test_core.py)."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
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


@pytest.mark.parametrize("order", [1, 2, 3])
def test_shared_basis_gradient_matches_its_formula_and_plain_autodiff(order):
    # the hand-written VJP against the derivatives written in numpy and against autodiff of
    # the same forward without it, for x and the knots; order 1's slope is a step, and x on
    # a knot gets relu's slope there, 0
    rng = np.random.default_rng(1)
    knots = np.sort(rng.uniform(-1, 1, (4, 5)), -1)
    x = rng.uniform(-2, 2, (64, 4))
    x[0] = knots[:, 2]
    weights = rng.normal(size=(64, order + 5, 4))  # dL/dbasis for L = sum(weights * basis)
    shifted = np.maximum(x[:, None, :] - knots.T[None], 0.0)  # (B, K, I)
    slopes = np.where(shifted > 0, order * shifted ** (order - 1), 0.0)
    powers = np.stack([(d + 1) * x**d for d in range(order)], 1)
    reference_x = (weights[:, :order] * powers).sum(1) + (weights[:, order:] * slopes).sum(1)
    reference_knots = -(weights[:, order:] * slopes).sum(0).T

    with jax.enable_x64(True):
        w = jnp.asarray(weights)
        args = (jnp.asarray(x), jnp.asarray(knots))
        ours = jax.grad(lambda x, t: (w * R.shared_basis_by_term(x, t, order)).sum(), (0, 1))(*args)
        plain_basis = R.shared_basis_by_term.fun  # the forward without its custom VJP
        plain = jax.grad(lambda x, t: (w * plain_basis(x, t, order)).sum(), (0, 1))(*args)
    chex.assert_trees_all_close(ours, (reference_x, reference_knots), atol=1e-10)
    chex.assert_trees_all_close(ours, plain, atol=1e-10)
    assert np.abs(reference_knots).min() > 0  # every knot has points above it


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


@pytest.mark.parametrize("knots", ["shared", "per-output"])
def test_layer_folds_the_x0_terms_into_the_bias_with_the_plain_formulas_values_and_gradients(
    knots,
):
    # apply_layer adds sum_i c_io0 to the bias instead of contracting a column of ones; the
    # plain formula contracts the whole basis (trukan_basis, checked against numpy above)
    cfg = dataclasses.replace(CFG, learnable_knots=True, knots=knots, coef_init="fan-in")
    layer = R.init_network(jax.random.PRNGKey(2), 7, 5, 6, cfg)["layer1"]
    layer["knot_logits"] = jax.random.normal(jax.random.PRNGKey(3), layer["knot_logits"].shape)
    x = jax.random.normal(jax.random.PRNGKey(4), (32, 6))

    def plain(layer, x):
        u = R.bounded_inputs(layer, x, cfg)
        basis = R.trukan_basis(u, R.layer_knots(layer, cfg), cfg.order)  # (B, I, [O,] k+1+K)
        spec = "bik,iok->bo" if basis.ndim == 3 else "biok,iok->bo"
        return jnp.einsum(spec, basis, layer["coef"]) + layer["bias"]

    def loss(apply):
        return lambda layer, x: (apply(layer, x) ** 2).sum()

    ours = R.apply_layer(layer, x, cfg)
    chex.assert_trees_all_close(ours, plain(layer, x), rtol=1e-5, atol=1e-6)
    grads = jax.grad(loss(lambda p, v: R.apply_layer(p, v, cfg)), argnums=(0, 1))(layer, x)
    chex.assert_trees_all_close(
        grads, jax.grad(loss(plain), argnums=(0, 1))(layer, x), rtol=1e-5, atol=1e-5
    )


def test_layer_norm_and_tanh_keep_huge_inputs_finite_where_the_powers_overflow_without():
    x = 1e4 * jax.random.normal(jax.random.PRNGKey(5), (16, 67))
    for norm in ("layernorm", "tanh", "none"):
        cfg = dataclasses.replace(CFG, learnable_knots=True, knots="per-output", norm=norm)
        params = R.init_network(jax.random.PRNGKey(4), 67, 42, 39, cfg)
        out, grads = jax.value_and_grad(lambda p, cfg=cfg: R.apply_network(p, x, cfg).sum())(params)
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


def test_learns_cartpole_swingup_far_above_its_untrained_and_a_random_policy(tmp_path):
    # Measured on the CPU at --preset tuned (d8f89dc, with its --tanh-mean), 64 envs, hidden
    # 16: the untrained policy scores 0.4 (--head-scale 0.01: its actions start near 0),
    # uniform random actions about 25 (64 episodes: 25.2 +- 18.3), and this run (seed 0) 189
    # after 61,440 steps and 229 after 122,880 (seeds 0-2 in one three-seed program: 166, 259
    # and 34, so at this size a seed can stay low: the test keeps seed 0). The paper's schedule
    # is no test of learning at a test's size: this test's run before (256 envs, 401,408 steps,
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
