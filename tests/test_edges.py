"""Each KAN file's edge functions (the curves edges.png draws) against numpy on layers set by
hand, and their importance ranking."""

import chex
import jax.numpy as jnp
import numpy as np

import common
import rpo_kan
import rpo_sinekan
import rpo_trukan

# A 3-input, 2-output first layer; obs statistics that leave the inputs as they are.
OBS = np.linspace(-0.9, 0.9, 50)[:, None] * np.array([1.0, -0.5, 0.25])
IDENTITY = common.init_obs_stats(3)


def _zero_layer(module, cfg, **set_leaves):
    layer = module.init_network(jnp.zeros(2, jnp.uint32), 3, 1, 2, cfg)["layer0"]
    layer = {k: jnp.zeros_like(v) for k, v in layer.items()} | set_leaves
    return {"layer0": layer}


def _only_edge_00(curves):
    importance = curves["importance"]
    assert np.unravel_index(np.argmax(importance), importance.shape) == (0, 0)
    np.testing.assert_allclose(
        np.delete(curves["phi"].reshape(len(curves["grid"]), -1), 0, 1), 0, atol=1e-6
    )


def test_trukan_edge_set_to_x_squared_is_x_squared_and_ranks_first():
    cfg = rpo_trukan.Config(task="walk", norm="none")
    coef = np.zeros((3, 2, cfg.order + 1 + cfg.num_knots), np.float32)
    coef[0, 0, 2] = 1.0  # the x^2 column of edge (0, 0)
    actor = _zero_layer(rpo_trukan, cfg, coef=jnp.asarray(coef))
    curves = common.edge_curves(rpo_trukan, actor, IDENTITY, jnp.asarray(OBS), cfg)
    chex.assert_shape(curves["phi"], (200, 3, 2))
    # the grid spans what each input saw in the episode
    np.testing.assert_allclose(curves["grid"][[0, -1]], [OBS.min(0), OBS.max(0)], rtol=1e-6)
    np.testing.assert_allclose(
        curves["phi"][:, 0, 0], curves["grid"][:, 0] ** 2, rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(curves["importance"][0, 0], np.std(OBS[:, 0] ** 2), rtol=1e-5)
    _only_edge_00(curves)
    np.testing.assert_allclose(
        curves["knots"], np.tile([-2 / 3, -1 / 3, 0, 1 / 3, 2 / 3], (3, 1)), atol=1e-6
    )


def test_trukan_edges_see_the_layer_normed_inputs_and_per_output_knots():
    cfg = rpo_trukan.Config(task="walk", knots="per-output", learnable_knots=True)
    actor = {"layer0": rpo_trukan.init_network(jnp.zeros(2, jnp.uint32), 3, 1, 2, cfg)["layer0"]}
    curves = common.edge_curves(rpo_trukan, actor, IDENTITY, jnp.asarray(OBS), cfg)
    centred = OBS - OBS.mean(1, keepdims=True)
    normed = centred / np.sqrt((centred**2).mean(1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(curves["inputs"], normed, rtol=1e-4, atol=1e-5)
    chex.assert_shape([curves["knots"], curves["initial_knots"]], [(3, 2, 5), (3, 2, 5)])
    # phi on the observed inputs, summed over inputs, plus the bias is the layer's output
    layer = actor["layer0"]
    direct = rpo_trukan.apply_layer(layer, jnp.asarray(OBS), cfg)
    edges = rpo_trukan.edge_functions(layer, jnp.asarray(OBS), cfg)
    np.testing.assert_allclose(
        edges["phi"](edges["inputs"]).sum(1) + layer["bias"], direct, rtol=1e-5, atol=1e-6
    )


def test_kan_edge_with_only_the_silu_branch_is_silu():
    cfg = rpo_kan.Config(task="walk")
    base = np.zeros((3, 2), np.float32)
    base[0, 0] = 1.0
    actor = _zero_layer(rpo_kan, cfg, base_weight=jnp.asarray(base))
    curves = common.edge_curves(rpo_kan, actor, IDENTITY, jnp.asarray(OBS), cfg)
    grid = curves["grid"][:, 0]
    np.testing.assert_allclose(
        curves["phi"][:, 0, 0], grid / (1 + np.exp(-grid)), rtol=1e-5, atol=1e-7
    )
    _only_edge_00(curves)


def test_sinekan_edge_with_one_amplitude_is_one_sine():
    cfg = rpo_sinekan.Config(task="walk")
    layer = rpo_sinekan.init_network(jnp.zeros(2, jnp.uint32), 3, 1, 2, cfg)["layer0"]
    amplitude = np.zeros((3, 2, cfg.grid), np.float32)
    amplitude[0, 0, 1] = 0.5
    actor = {"layer0": {**layer, "amplitude": jnp.asarray(amplitude)}}
    curves = common.edge_curves(rpo_sinekan, actor, IDENTITY, jnp.asarray(OBS), cfg)
    phase = float(rpo_sinekan.sine_phases(3, cfg.grid)[0, 1])
    grid = curves["grid"][:, 0]
    np.testing.assert_allclose(
        curves["phi"][:, 0, 0], 0.5 * np.sin(2 * grid + phase), rtol=1e-5, atol=1e-6
    )
    _only_edge_00(curves)
