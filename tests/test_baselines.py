"""rpo_kan.py, rpo_sinekan.py and rpo_mlp.py: their networks against references (scipy's
B-splines, numpy's sines, CleanRL's and Brax PPO's MLPs), their budgets, each end to end."""

import dataclasses
import functools
import json
import math
import subprocess
import sys
import types
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline

import common
import rpo_kan
import rpo_mlp
import rpo_sinekan
import rpo_trukan
from conftest import fresh_runners, train_small

KAN_CFG = rpo_kan.Config(task="walk").resolved()
SINE_CFG = rpo_sinekan.Config(task="walk").resolved()


def test_bspline_basis_matches_scipy_inside_and_outside_the_grid():
    knots = np.asarray(rpo_kan.spline_grid(KAN_CFG), np.float64)
    assert len(knots) == 5 + 2 * 3 + 1
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-1, 1, 200), rng.uniform(-3, 3, 200)])
    with jax.enable_x64(True):
        ours = np.asarray(rpo_kan.bspline_basis(jnp.asarray(x[:, None]), jnp.asarray(knots), 3))[
            :, 0
        ]
    chex.assert_shape(ours, (400, 8))
    reference = np.stack(
        [
            np.nan_to_num(BSpline.basis_element(knots[j : j + 5], extrapolate=False)(x))
            for j in range(8)
        ],
        -1,
    )
    np.testing.assert_allclose(ours, reference, atol=1e-6)
    inside = np.abs(x) < 1
    design = BSpline.design_matrix(x[inside], knots, 3).toarray()
    np.testing.assert_allclose(ours[inside], design, atol=1e-6)
    np.testing.assert_allclose(ours[inside].sum(-1), 1.0, atol=1e-6)  # partition of unity
    assert (ours[np.abs(x) >= 1 + 3 * 0.4] == 0).all()


def test_bspline_basis_gradient_matches_scipys_derivative_and_plain_autodiff():
    # the hand-written VJP against scipy's spline derivatives (float64) and against autodiff
    # of the same forward without it, inside the grid, across it and far outside. The knots in
    # float64: float32's are uneven by 1e-7, which the uniform-grid slope turns into 3e-6
    with jax.enable_x64(True):
        knots = np.asarray(rpo_kan.spline_grid(KAN_CFG))
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-1, 1, 300), rng.uniform(-3, 3, 300), [-50.0, 50.0]])
    x = x.reshape(-1, 2)
    weights = rng.normal(size=x.shape + (8,))  # dL/dB for L = sum(weights * B(x))
    derivatives = np.stack(
        [
            np.nan_to_num(
                BSpline.basis_element(knots[j : j + 5], extrapolate=False).derivative()(x)
            )
            for j in range(8)
        ],
        -1,
    )
    reference = (weights * derivatives).sum(-1)
    with jax.enable_x64(True):
        grid, w = jnp.asarray(knots), jnp.asarray(weights)
        ours = jax.grad(lambda x: (w * rpo_kan.bspline_basis(x, grid, 3)).sum())(jnp.asarray(x))

        def unassisted(x):  # the same forward, differentiated by autodiff
            cell, values, _ = rpo_kan.nonzero_splines(x, grid, 3)
            return (w * rpo_kan.place_splines(cell, values, 8)).sum()

        plain = jax.grad(unassisted)(jnp.asarray(x))
    np.testing.assert_allclose(ours, reference, atol=1e-9)
    chex.assert_trees_all_close(ours, plain, atol=1e-9)
    assert (np.asarray(ours)[np.abs(x) >= 1 + 3 * 0.4] == 0).all()
    assert np.abs(reference).max() > 1.0  # the slopes are not all near zero


def test_kan_layer_matches_its_spline_sum_written_as_an_einsum():
    # apply_layer contracts a flattened basis in one matmul; the einsum over (I, O, F) is the
    # formula as written, and the two agree to float rounding in values and in every gradient
    cfg = KAN_CFG
    layer = rpo_kan.init_layer(jax.random.PRNGKey(0), 7, 5, cfg)
    layer["spline_weight"] = jax.random.normal(jax.random.PRNGKey(1), layer["spline_weight"].shape)
    x = 1.5 * jax.random.normal(jax.random.PRNGKey(2), (64, 7))

    def einsum_layer(layer, x):
        bases = rpo_kan.bspline_basis(x, rpo_kan.spline_grid(cfg), cfg.order)
        weights = layer["spline_weight"] * layer["spline_scaler"][..., None]
        return jax.nn.silu(x) @ layer["base_weight"] + jnp.einsum("bif,iof->bo", bases, weights)

    def loss(apply):
        return jax.grad(lambda layer, x: (apply(layer, x) ** 2).sum(), argnums=(0, 1))

    ours = rpo_kan.apply_layer(layer, x, cfg)
    chex.assert_trees_all_close(ours, einsum_layer(layer, x), atol=1e-5, rtol=1e-5)
    chex.assert_trees_all_close(
        loss(lambda layer, x: rpo_kan.apply_layer(layer, x, cfg))(layer, x),
        loss(einsum_layer)(layer, x),
        atol=1e-5,
        rtol=1e-5,
    )
    assert float(jnp.abs(ours).max()) > 1.0  # the splines, not only the SiLU branch, contribute


def test_kan_layer_far_off_grid_is_finite_and_the_silu_branch_keeps_gradient():
    cfg = KAN_CFG
    layer = rpo_kan.init_layer(jax.random.PRNGKey(0), 3, 2, cfg)
    x = jnp.array([[50.0, -50.0, 7.0]])
    grads = jax.grad(lambda x: rpo_kan.apply_layer(layer, x, cfg).sum())(x)
    chex.assert_tree_all_finite(grads)
    assert (jnp.abs(grads) > 0).all()
    spline_grads = jax.grad(lambda p: rpo_kan.apply_layer(p, x, cfg).sum())(layer)["spline_weight"]
    np.testing.assert_array_equal(spline_grads, 0.0)


def test_kan_init_is_small_splines_and_uniform_base_weights():
    layer = rpo_kan.init_layer(jax.random.PRNGKey(1), 64, 32, KAN_CFG)
    bound = 1 / math.sqrt(64)
    assert float(jnp.abs(layer["base_weight"]).max()) <= bound
    assert float(jnp.abs(layer["base_weight"]).max()) > 0.9 * bound
    assert float(jnp.abs(layer["spline_weight"]).max()) <= 0.05 / 5


def numpy_sinekan(x, amplitude, freq, phases, bias):
    out = np.zeros((x.shape[0], amplitude.shape[1]))
    for o in range(amplitude.shape[1]):
        for i in range(x.shape[1]):
            for g in range(len(freq)):
                out[:, o] += amplitude[i, o, g] * np.sin(freq[g] * x[:, i] + phases[i, g])
    return out + bias


def test_sinekan_forward_matches_a_direct_numpy_evaluation():
    cfg = SINE_CFG
    layer = rpo_sinekan.init_layer(jax.random.PRNGKey(2), 4, 3, cfg, first=True)
    assert cfg.grid == 5  # the paper's grid for every model
    np.testing.assert_allclose(layer["freq"], np.arange(1, 6))
    x = np.random.default_rng(3).normal(size=(6, 4)).astype(np.float32)
    scale = np.prod(
        [rpo_sinekan.PHASE_A * n**-rpo_sinekan.PHASE_K + rpo_sinekan.PHASE_C for n in range(1, 5)]
    )
    phases = np.array([[(g / 6 + np.pi * i / 3) * scale for g in range(1, 6)] for i in range(4)])
    np.testing.assert_allclose(rpo_sinekan.sine_phases(4, 5), phases, rtol=1e-6)
    expected = numpy_sinekan(
        x,
        np.asarray(layer["amplitude"]),
        np.asarray(layer["freq"]),
        phases,
        np.asarray(layer["bias"]),
    )
    np.testing.assert_allclose(
        rpo_sinekan.apply_layer(layer, jnp.asarray(x).T, cfg).T, expected, rtol=1e-4, atol=1e-5
    )
    later = rpo_sinekan.init_layer(jax.random.PRNGKey(2), 4, 3, cfg, first=False)
    np.testing.assert_allclose(later["freq"], np.arange(1, 6) / 6, rtol=1e-6)
    np.testing.assert_allclose(later["bias"], 1 / 3)
    g_everywhere = dataclasses.replace(cfg, freq_init="g")  # only the later frequencies change
    later_g = rpo_sinekan.init_layer(jax.random.PRNGKey(2), 4, 3, g_everywhere, first=False)
    np.testing.assert_allclose(later_g["freq"], np.arange(1, 6))
    chex.assert_trees_all_close(
        {k: v for k, v in later_g.items() if k != "freq"},
        {k: v for k, v in later.items() if k != "freq"},
    )
    low = dataclasses.replace(cfg, freq_init="low")  # the later layers' g / (G+1) in the first too
    first_low = rpo_sinekan.init_layer(jax.random.PRNGKey(2), 4, 3, low, first=True)
    np.testing.assert_allclose(first_low["freq"], np.arange(1, 6) / 6, rtol=1e-6)
    chex.assert_trees_all_close(
        {k: v for k, v in first_low.items() if k != "freq"},
        {k: v for k, v in layer.items() if k != "freq"},
    )
    later_low = rpo_sinekan.init_layer(jax.random.PRNGKey(2), 4, 3, low, first=False)
    chex.assert_trees_all_close(later_low, later)


def test_sinekan_sine_and_its_derivative_match_numpy_sin_and_cos():
    t = np.linspace(-100, 100, 400_001).astype(np.float32)
    exact = t.astype(np.float64)
    value = np.asarray(jax.jit(rpo_sinekan.sine)(jnp.asarray(t)))
    slope = np.asarray(jax.jit(jax.vmap(jax.grad(rpo_sinekan.sine)))(jnp.asarray(t)))
    assert np.abs(value - np.sin(exact)).max() < 3e-7
    assert np.abs(slope - np.cos(exact)).max() < 3e-7
    huge = jnp.asarray([-1e30, -3e7, 3e7, 1e30], jnp.float32)
    assert float(jnp.abs(rpo_sinekan.sine(huge)).max()) <= 1.0


def test_sinekan_gradients_match_a_jnp_sin_layer():
    """The frequencies' and inputs' gradients through the matmul-and-sine basis are those of
    the plain broadcast with jnp.sin."""
    cfg = SINE_CFG
    layer = rpo_sinekan.init_layer(jax.random.PRNGKey(4), 7, 5, cfg, first=True)
    x = jax.random.normal(jax.random.PRNGKey(5), (16, 7))
    phases = rpo_sinekan.sine_phases(7, cfg.grid)

    def plain(layer, x):
        basis = jnp.sin(x[..., None] * layer["freq"] + phases)
        return jnp.einsum("big,iog->bo", basis, layer["amplitude"]) + layer["bias"]

    def loss(apply):
        return jax.grad(lambda layer, x: (jnp.tanh(apply(layer, x)) ** 2).sum(), (0, 1))

    got = loss(lambda layer, x: rpo_sinekan.apply_layer(layer, x.T, cfg).T)(layer, x)
    chex.assert_trees_all_close(got, loss(plain)(layer, x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_sinekan_network_features_first_is_the_batch_first_network(layer_norm):
    """apply_network runs its layers features first (I, B); the plain batch-first network with
    jnp.sin and a LayerNorm over each row's features gives the same outputs and gradients."""
    cfg = dataclasses.replace(SINE_CFG, layer_norm=layer_norm)
    params = rpo_sinekan.init_network(jax.random.PRNGKey(6), 7, 4, 9, cfg)
    for layer in params.values():  # LayerNorm parameters away from their 1 and 0
        layer.update({k: v * 1.3 + 0.2 for k, v in layer.items() if k.startswith("ln_")})
    x = jax.random.normal(jax.random.PRNGKey(7), (2, 16, 7))

    def plain(params, x):
        h = x
        for i in range(3):
            layer = params[f"layer{i}"]
            if layer_norm:
                mean, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
                h = (h - mean) / jnp.sqrt(var + 1e-5) * layer["ln_scale"] + layer["ln_bias"]
            phases = rpo_sinekan.sine_phases(h.shape[-1], cfg.grid)
            basis = jnp.sin(h[..., None] * layer["freq"] + phases)
            h = jnp.einsum("nbig,iog->nbo", basis, layer["amplitude"]) + layer["bias"]
        return h

    def loss(apply):
        return jax.grad(lambda params, x: (jnp.tanh(apply(params, x)) ** 2).sum(), (0, 1))

    ours = functools.partial(rpo_sinekan.apply_network, cfg=cfg)
    assert ("ln_scale" in params["layer1"]) == layer_norm
    # float32 through three layers, our sine against XLA's: a wrong layout is off by O(1)
    chex.assert_trees_all_close(ours(params, x), plain(params, x), rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(loss(ours)(params, x), loss(plain)(params, x), rtol=1e-4, atol=1e-5)


def test_sinekan_head_scale_scales_the_actors_output_layer_only():
    scaled = dataclasses.replace(SINE_CFG, head_scale=0.01)
    key, x = jax.random.PRNGKey(4), jax.random.normal(jax.random.PRNGKey(5), (64, 4))
    code, small = (rpo_sinekan.init_network(key, 4, 4, 85, cfg) for cfg in (SINE_CFG, scaled))
    np.testing.assert_allclose(code["layer2"]["bias"], 1 / 4)  # the SineKAN code's init
    for name, leaf in small["layer2"].items():
        np.testing.assert_allclose(leaf, code["layer2"][name] * (0.01 if name != "freq" else 1))
    chex.assert_trees_all_close(
        {k: small[k] for k in ("layer0", "layer1")},
        {k: code[k] for k in ("layer0", "layer1")},
        rtol=1e-6,
    )
    chex.assert_trees_all_close(
        *(rpo_sinekan.init_network(key, 4, 1, 85, cfg) for cfg in (SINE_CFG, scaled)), rtol=1e-6
    )  # the critic's init
    mean = rpo_sinekan.policy_mean_std(small, x, scaled)[0]
    assert float(jnp.abs(mean).max()) < 0.05  # near 0, as the MLP's first actions
    with pytest.raises(ValueError, match="head-scale"):
        rpo_sinekan.validate_network(dataclasses.replace(SINE_CFG, head_scale=0.0))


def test_sinekan_fan_in_amplitude_init_lets_the_hidden_layers_see_the_input():
    """The SineKAN code's amplitudes (/ fan_out) leave the second hidden layer almost constant
    over standard-normal inputs; / sqrt(fan_in) gives it an MLP's spread (docs/tuning.md)."""
    key, x = jax.random.PRNGKey(4), jax.random.normal(jax.random.PRNGKey(5), (1024, 4))
    fan_in = dataclasses.replace(SINE_CFG, amplitude_init="fan-in")
    code, scaled = (rpo_sinekan.init_network(key, 4, 2, 85, cfg) for cfg in (SINE_CFG, fan_in))

    def hidden_spread(params, cfg):
        h = x.T  # the layers take their inputs features first
        for i in range(2):
            h = rpo_sinekan.apply_layer(params[f"layer{i}"], h, cfg)
        return float(h.std(1).mean())

    assert hidden_spread(code, SINE_CFG) < 1e-3 and 0.02 < hidden_spread(scaled, fan_in) < 0.2
    for i, (fan_in_i, fan_out_i) in enumerate([(4, 85), (85, 85), (85, 2)]):
        np.testing.assert_allclose(
            scaled[f"layer{i}"]["amplitude"],
            code[f"layer{i}"]["amplitude"] * fan_out_i / fan_in_i**0.5,
            rtol=1e-6,
        )
        chex.assert_trees_all_close(
            scaled[f"layer{i}"]["bias"], code[f"layer{i}"]["bias"], rtol=1e-6
        )


def test_baselines_default_to_the_papers_grid_5_without_layer_norm():
    for cfg in (KAN_CFG, SINE_CFG):
        assert cfg.grid == 5 and not cfg.layer_norm


@pytest.mark.parametrize("module", [rpo_kan, rpo_sinekan])
def test_parameter_counts_fit_the_paper_budgets(module):
    cfg = module.Config(task="walk").resolved()
    hidden = module.choose_hidden(67, 21, cfg)
    policy, value = module.network_sizes(67, 21, hidden, cfg)
    assert 46_000 <= policy <= 54_000 and 35_000 <= value <= 41_000, (hidden, policy, value)


FIRST_WEIGHT = {
    rpo_trukan: "coef",
    rpo_kan: "spline_weight",
    rpo_sinekan: "amplitude",
    rpo_mlp: "weight",
}  # a trained weight of each network's first layer


@pytest.mark.parametrize("module", [rpo_kan, rpo_sinekan, rpo_mlp])
def test_end_to_end_writes_finite_metrics_and_a_checkpoint(module, tmp_path):
    # A small task: what is humanoid-specific (the env's sizes, the width they give, its
    # checkpoint fields) is tested without training; here each network trains end to end.
    check_end_to_end(module, *train_small(module, tmp_path / "run"))


def test_trukan_end_to_end_writes_finite_metrics_and_a_checkpoint(trukan_run):
    check_end_to_end(rpo_trukan, *trukan_run)  # the run test_edges draws, trained once


def check_end_to_end(module, cfg, runner, run_dir, printed):
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in records] == [0, 64, 128]  # step 0: the untrained policy
    first, last = records[0]["eval_return_mean"], records[-1]["eval_return_mean"]
    assert f"eval return {first:.2f} at step 0 -> {last:.2f} at step 128" in printed
    for record in records:
        assert all(np.isfinite(v) for v in record.values() if isinstance(v, float))
        assert {"eval_return_mean", "sps", "learning_rate"} <= set(record)
        assert record["device"] == jax.devices()[0].device_kind  # the table's card column
    for record in records[1:]:
        assert {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"} <= set(record)
    chex.assert_tree_all_finite(runner.params)
    initial = fresh_runners(module, cfg).params
    assert not np.allclose(
        runner.params["actor"]["layer0"][FIRST_WEIGHT[module]],
        initial["actor"]["layer0"][FIRST_WEIGHT[module]],
    )
    assert (run_dir / "checkpoint.npz").stat().st_size > 0
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    # every KAN run draws its edge functions; an MLP has none
    assert (run_dir / "edges.png").exists() == (module is not rpo_mlp)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["model"] == module.model_name(cfg) and config["algorithm"] == module.__name__
    check_provenance(config["provenance"], Path(module.__file__).parent)


def check_provenance(source, code_dir):
    """A run in a git checkout records its HEAD (outside one, that it is not in one)."""
    head = subprocess.run(
        ["git", "-C", str(code_dir), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    expected = head.stdout.strip() if head.returncode == 0 else "not a git checkout"
    assert source["commit"] == expected
    assert isinstance(source["dirty"], bool) == (head.returncode == 0)
    assert set(source["packages"]) == {"jax", "jaxlib", "mujoco", "mujoco-mjx", "playground"}
    assert source["packages"]["jax"] == jax.__version__
    assert source["backend"] == jax.default_backend()
    assert source["device_kind"] == jax.devices()[0].device_kind
    assert source["host_count"] == 1 and source["argv"] == sys.argv


def test_mlp_is_cleanrls_orthogonal_tanh_net_at_the_value_budget():
    cfg = rpo_mlp.Config(task="walk").resolved()
    hidden = rpo_mlp.choose_hidden(67, 21, cfg)
    policy, value = rpo_mlp.network_sizes(67, 21, hidden, cfg)
    # One width for actor and critic, as every model: the value budget fits, the policy is
    # ~10% under it (an MLP's counts grow as h^2 for both).
    assert hidden == 163 and abs(value / 38_000 - 1) < 0.01 and 44_000 < policy < 50_000
    actor = rpo_mlp.init_network(jax.random.PRNGKey(0), 67, 42, hidden, cfg)
    critic = rpo_mlp.init_network(jax.random.PRNGKey(1), 67, 1, hidden, cfg)
    for weight, gain in (
        (actor["layer0"]["weight"], 2**0.5),
        (actor["layer1"]["weight"], 2**0.5),
        (actor["layer2"]["weight"], 0.01),
        (critic["layer2"]["weight"], 1.0),
    ):
        short = min(weight.shape)
        gram = weight @ weight.T if weight.shape[0] == short else weight.T @ weight
        np.testing.assert_allclose(gram, gain**2 * np.eye(short), atol=1e-5 * max(gain**2, 1))
    x = jax.random.normal(jax.random.PRNGKey(2), (5, 67))
    h = np.tanh(np.tanh(np.asarray(x) @ actor["layer0"]["weight"]) @ actor["layer1"]["weight"])
    np.testing.assert_allclose(
        rpo_mlp.apply_network(actor, x, cfg),
        h @ np.asarray(actor["layer2"]["weight"]),
        rtol=1e-4,
        atol=1e-6,
    )


def test_mlp_brax_widths_are_brax_ppos_4_x_32_policy_and_5_x_256_value_networks():
    cfg = rpo_mlp.Config(widths="brax", activation="silu")
    # By hand, PointMass (4 observations, 2 actions): (4 + 1) 32 + 3 (33 x 32) + 33 x 4 and
    # (4 + 1) 256 + 4 (257 x 256) + 257; --hidden does not enter.
    assert rpo_mlp.network_sizes(4, 2, 7, cfg) == (3_460, 264_705)
    assert rpo_mlp.network_sizes(4, 2, 7, dataclasses.replace(cfg, widths="brax-policy")) == (
        3_460,
        5 * 7 + 8 * 7 + 8,
    )
    assert rpo_mlp.network_sizes(4, 2, 7, dataclasses.replace(cfg, widths="brax-value")) == (
        5 * 7 + 8 * 7 + 8 * 4,
        264_705,
    )
    critic = rpo_mlp.init_network(jax.random.PRNGKey(0), 4, 1, 7, cfg)
    x = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (3, 4)))
    h = x
    for i in range(5):  # five hidden SiLU layers, then a linear output
        h = h @ np.asarray(critic[f"layer{i}"]["weight"])
        h = h / (1 + np.exp(-h))
    np.testing.assert_allclose(
        rpo_mlp.apply_network(critic, x, cfg),
        h @ np.asarray(critic["layer5"]["weight"]),
        rtol=1e-4,
        atol=1e-5,
    )
    assert rpo_mlp.PRESETS["brax"]["widths"] == "brax" and "widths" not in rpo_mlp.PRESETS["tuned"]


def test_hidden_at_brax_widths_is_refused_with_one_line(capsys):
    code = rpo_mlp.main(["--preset", "brax", "--hidden", "64", "--task", "CartpoleBalance"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and lines == [
        "error: --hidden 64 sizes no layer at --widths brax (as "
        "--preset brax sets); give --widths hidden, brax-policy or "
        "brax-value with it"
    ]
    cfg = rpo_mlp.Config(preset="brax", widths="hidden", hidden=64)  # the ablation's way
    rpo_mlp.validate_network(cfg)


def test_seeds_initialise_one_after_another_so_that_no_batch_of_qrs_deadlocks_the_cpu():
    # A vmapped init of three seeds at --widths brax (batches of 256 x 256 QRs) deadlocked
    # jaxlib 0.10.2's CPU thread pool in 3 of 3 full runs on 2 cores (docs/design.md).
    cfg = rpo_mlp.Config(widths="brax")

    def init(key):
        actor_key, critic_key = jax.random.split(key)
        return (
            rpo_mlp.init_network(actor_key, 5, 2, 7, cfg),
            rpo_mlp.init_network(critic_key, 5, 1, 7, cfg),
        )

    trainer = types.SimpleNamespace(cfg=types.SimpleNamespace(seed=5, num_seeds=3), init=init)
    program = str(jax.make_jaxpr(lambda: common.init_runners(trainer))())
    qrs = [line for line in program.splitlines() if " = qr[" in line]
    assert any("f32[256,256]" in line for line in qrs), qrs  # the critic's, one matrix each
    assert not any("[3," in line for line in qrs), qrs  # not a batch of the three seeds
    seeds = common.init_runners(trainer)
    for s in range(3):  # what each seed's own key gives (another program: to rounding)
        single = jax.jit(init)(jax.random.PRNGKey(5 + s))
        chex.assert_trees_all_close(common.seed_slice(seeds, s), single, rtol=1e-5, atol=1e-6)
