"""What a trained policy looks like: each KAN file's edge functions against numpy on layers set
by hand, the importance ranking, and `analyze.py edges` / `video` on a short real run."""

import dataclasses
import json

import chex
import jax.numpy as jnp
import numpy as np
import pytest

import analyze
import common
import rpo_kan
import rpo_sinekan
import rpo_trukan

from conftest import DRAWN_EDGES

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


@pytest.fixture(scope="module")
def short_run(trukan_run):
    """A finished TruKAN-Learnable run on CartpoleBalance (128 steps; conftest's trukan_run)."""
    return trukan_run[2]


def test_every_kan_run_ends_with_an_edges_png_and_the_command_draws_one(
    short_run, tmp_path, capsys, monkeypatch
):
    assert (short_run / "edges.png").stat().st_size > 10_000
    out = tmp_path / "edges.png"
    assert analyze.main(["edges", str(short_run), "-o", str(out), "--top", "4"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert f"wrote {out}" in capsys.readouterr().out
    # The command replays the run's own last evaluation: the curves the run drew. Its
    # evaluation is another compiled program than the run's, so the floats agree to rounding,
    # not bit for bit. Rounding differences grow along the 1000-step episode: replayed under
    # another instruction set (XLA_FLAGS=--xla_cpu_max_isa=AVX) its inputs moved by up to
    # 1.3e-3, the grid, spreads and curves by under 1e-6. Another episode, checkpoint or
    # normaliser moves them by far more than these tolerances.
    replayed = []
    monkeypatch.setattr(common, "plot_edges", lambda curves, *args, **kw: replayed.append(curves))
    assert analyze.main(["edges", str(short_run), "-o", str(tmp_path / "same.png")]) == 0
    drawn = DRAWN_EDGES[short_run]
    assert set(replayed[0]) == set(drawn)
    for name in drawn:
        atol = 5e-2 if name == "inputs" else 1e-4
        np.testing.assert_allclose(
            replayed[0][name], drawn[name], rtol=1e-4, atol=atol, err_msg=name
        )


def test_video_renders_the_asked_frames_at_the_asked_size(short_run, tmp_path, capsys):
    import imageio_ffmpeg

    out = tmp_path / "episode.mp4"
    assert (
        analyze.main(
            [
                "video",
                str(short_run),
                "-o",
                str(out),
                "--steps",
                "12",
                "--width",
                "64",
                "--height",
                "48",
            ]
        )
        == 0
    )
    assert "rendered 12/12 frames" in capsys.readouterr().out
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    first = next(reader)
    assert frames == 12 and meta["size"] == (64, 48)
    picture = np.frombuffer(first, np.uint8).reshape(48, 64, 3)
    assert picture.std() > 5  # a rendered scene, not a blank frame


@pytest.mark.parametrize("case", ["missing", "foreign", "mlp", "no-checkpoint"])
def test_edges_of_a_missing_foreign_or_mlp_run_is_one_line_and_exit_2(
    case, short_run, tmp_path, capsys
):
    run_dir = tmp_path / case
    if case != "missing":
        run_dir.mkdir()
        config = json.loads((short_run / "config.json").read_text())
        config = {
            "foreign": {"tool": "other"},
            "mlp": {**config, "algorithm": "rpo_mlp"},
            "no-checkpoint": config,
        }[case]
        (run_dir / "config.json").write_text(json.dumps(config))
    assert analyze.main(["edges", str(run_dir), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert {
        "missing": "is not a run directory",
        "foreign": "does not name the rpo file",
        "mlp": "no edge functions",
        "no-checkpoint": "does not exist",
    }[case] in err[0]
    assert not (tmp_path / "x.png").exists()


def test_bad_video_size_is_one_line_and_exit_2(short_run, tmp_path, capsys):
    assert analyze.main(["video", str(short_run), "--width", "63"]) == 2
    assert capsys.readouterr().err.startswith("error: --width and --height must be even")


def test_the_evaluation_records_its_first_episode_from_the_checkpointed_policy(short_run):
    trainer, runner, env_steps = analyze.load_trained(short_run, num_eval_envs=1)
    assert dataclasses.asdict(trainer.cfg)["hidden"] == 6 and env_steps == 128  # the run's own
    episode = analyze.evaluation_episode(trainer, runner, env_steps)
    chex.assert_shape([episode["obs"], episode["qpos"]], [(1000, 5), (1000, 2)])
    assert int(episode["length"]) == 1000
    assert np.ptp(episode["qpos"], axis=0).min() > 0  # the cart and the pole both move
