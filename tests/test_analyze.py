"""analyze.py: the plot, the results table, the edges and video commands on a finished run,
bad input as one error line."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import chex
import numpy as np
import pytest

import analyze
import common
from conftest import DRAWN_EDGES, fake_run


def test_plot_command_writes_a_png_from_two_fake_runs(tmp_path):
    fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
    fake_run(tmp_path / "b", "TruKAN-Fixed", 1, 5.0)
    fake_run(tmp_path / "c", "KAN", 0, 2.0)
    out = tmp_path / "fig.png"
    result = subprocess.run(
        [
            sys.executable,
            str(analyze.__file__),
            "plot",
            str(tmp_path / "a"),
            str(tmp_path / "b"),
            str(tmp_path / "c"),
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    curves = analyze.cell_curves(analyze.load_runs([str(tmp_path / n) for n in "abc"]))
    steps, mean, low, high = common.aggregate(curves[("walk", "TruKAN-Fixed")])
    np.testing.assert_allclose(mean, 2.5 + 10.0 * np.arange(1, 6))
    np.testing.assert_allclose(high - low, 5.0)


def test_plot_metric_draws_a_training_metric_averaged_over_actions_and_seeds(tmp_path, capsys):
    runs = [tmp_path / "s0", tmp_path / "s1"]
    for seed, run in enumerate(runs):  # as a trainer's: the evaluation at 0 steps has no std
        fake_run(run, "KAN", seed, 0.0)
        common.append_metrics(run, {"seed": seed, "env_steps": 0})
        for step in range(1, 6):
            stds = [0.5 + 0.1 * step + 0.2 * seed, 0.7 + 0.1 * step + 0.2 * seed]
            common.append_metrics(run, {"seed": seed, "env_steps": step * 10**6, "std": stds})
    curves = analyze.cell_curves(analyze.load_runs([str(run) for run in runs]), "std")
    seeds = curves[("walk", "KAN")]
    chex.assert_trees_all_close(seeds[1][1], 0.8 + 0.1 * np.arange(1, 6))  # seed 1's means
    steps, mean, low, high = common.aggregate(seeds)
    chex.assert_trees_all_close(
        (steps, mean, high - low),
        (1e6 * np.arange(1, 6), 0.7 + 0.1 * np.arange(1, 6), np.full(5, 0.2)),
    )
    out = tmp_path / "std.png"
    code = analyze.main(["plot", "--metric", "std", *map(str, runs), "-o", str(out)])
    assert code == 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000
    # A run that logs no std (Brax PPO's) is an error that names it, and nothing is drawn
    fake_run(tmp_path / "brax", "Brax-PPO", 0, 0.0)
    capsys.readouterr()
    code = analyze.main(["plot", "--metric", "std", str(tmp_path / "brax"), "-o", str(out) + "2"])
    assert code == 2 and not Path(str(out) + "2").exists()
    assert capsys.readouterr().err == "error: the Brax-PPO runs on walk record no 'std'\n"


def test_plot_command_fails_cleanly_on_a_missing_run(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(analyze.__file__),
            "plot",
            str(tmp_path / "x"),
            "-o",
            str(tmp_path / "f.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "error:" in result.stderr and "Traceback" not in result.stderr


def test_table_command_gives_last_and_peak_return_seeds_and_steps(tmp_path):
    fake_run(tmp_path / "a", "TruKAN-Fixed", 0, 0.0)
    fake_run(tmp_path / "b", "TruKAN-Fixed", 1, 5.0)
    (tmp_path / "b" / "metrics.jsonl").write_text(  # seed 1 fell back at its last eval
        (tmp_path / "b" / "metrics.jsonl")
        .read_text()
        .replace('"eval_return_mean": 55.0', '"eval_return_mean": 1.0')
    )
    fake_run(tmp_path / "c", "KAN", 0, 2.0)
    result = subprocess.run(
        [sys.executable, str(analyze.__file__), "table", *(str(tmp_path / n) for n in "abc")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    rows = result.stdout.strip().splitlines()
    assert rows[0] == "#### HumanoidWalk"
    assert rows[4] == "| KAN | 52.0 | 52.0 | 1 | 5.00M |" + " not recorded |" * 3
    # seed 0 ends at its peak 50, seed 1 peaks at 45 and ends at 1
    assert rows[5] == (
        "| TruKAN-Fixed | 25.5 (1.0 - 50.0) | 47.5 (45.0 - 50.0) | 2 | 5.00M |"
        + " not recorded |" * 3
    )


def test_table_gives_training_steps_per_second_and_wall_time_of_both_record_kinds(tmp_path):
    rpo, brax = tmp_path / "rpo", tmp_path / "brax"
    for path, model in ((rpo, "MLP"), (brax, "Brax-PPO")):
        path.mkdir()
        (path / "config.json").write_text(json.dumps({"task": "FingerSpin", "model": model}))
    for steps, train_seconds in ((0, 0.0), (1000, 2.0), (2000, 4.0), (3000, 1.0)):
        for seed in (0, 1):  # two seeds in one program: 2000 env steps per interval
            common.append_metrics(
                rpo,
                {
                    "seed": seed,
                    "env_steps": steps,
                    "eval_return_mean": 1.0,
                    "train_seconds": train_seconds,
                    "wall_time": 60.0 + steps,
                },
            )
    for steps, sps in ((0, 0.0), (500, 90.0), (1000, 300.0), (1500, 310.0)):
        common.append_metrics(
            brax,
            {
                "seed": 0,
                "env_steps": steps,
                "eval_return_mean": 2.0,
                "sps": sps,
                "wall_time": 10.0 + steps / 10,
            },
        )
    rows = analyze.results_table([str(rpo), str(brax)]).splitlines()
    # rpo: 1000, 500 and 2000 steps/s, median 1000, ended at 3060 s; brax: median of 90, 300, 310
    assert rows[4] == "| Brax-PPO | 2.0 | 2.0 | 1 | 0.00M | 300 | 2m40s | not recorded |"
    assert rows[5] == (
        "| MLP | 1.0 (1.0 - 1.0) | 1.0 (1.0 - 1.0) | 2 | 0.00M | 1,000 | 51m00s | not recorded |"
    )


def test_table_by_setting_gives_a_row_per_model_and_setting_with_the_asked_columns(tmp_path):
    for setting, kl in (("tuned", 0.2), ("tuned+kl", 0.02)):
        run_dir = tmp_path / "study" / setting / "mlp-walk"
        run_dir.parent.mkdir(parents=True)
        fake_run(run_dir, "MLP", 0, kl * 100)
        commit = {"tuned": "a" * 40, "tuned+kl": "b" * 40}[setting]
        (run_dir / "config.json").write_text(
            json.dumps(
                {"task": "walk", "model": "MLP", "provenance": {"commit": commit, "dirty": False}}
            )
        )
        records = common.read_metrics(run_dir)
        for i, record in enumerate(records[1:]):  # a logged KL, clip fraction and entropy
            record.update(approx_kl=kl * (i + 1), clip_fraction=0.1, entropy=float(i))
            record.update(std=[0.1 * i, 0.3 * i], std_push=[kl * i, kl])  # per action
            record.update(kl_first_epoch=kl * (i + 1) / 10)
        common.write_metrics(run_dir, records)
    dirs = sorted(str(p) for p in (tmp_path / "study").glob("*/*"))
    rows = analyze.results_table(
        dirs,
        columns=("last", "kl", "kl-first", "clip", "entropy", "std", "std-push", "commit"),
        by_setting=True,
    ).splitlines()
    assert rows[2] == (
        "| model, setting | last eval return | approx-KL (median) | KL after one pass (median) | "
        "clip fraction (median) | entropy at the end | std at the end (mean over actions) | "
        "std push (median) | commit |"
    )
    # KL over chunks 2-5 (step 1M has no training metrics here): 0.2 x (1..4), median 0.5, and
    # a tenth of that after one pass. The std's two actions at the last chunk: 0.3 and 0.9. The
    # push over chunks and actions: 0, kl, kl, kl, kl, kl, 2 kl, 3 kl, median kl.
    assert rows[4] == "| MLP, tuned | 70.0 | 0.5 | 0.05 | 0.1 | 3.00 | 0.60 | 0.2 | aaaaaaa |"
    assert rows[5] == "| MLP, tuned+kl | 52.0 | 0.05 | 0.005 | 0.1 | 3.00 | 0.60 | 0.02 | bbbbbbb |"
    with pytest.raises(ValueError, match="unknown column.*bogus"):
        analyze.results_table(dirs, columns=("bogus",))


def test_table_names_the_card_and_marks_the_paper_cells_without_a_run(tmp_path):
    fake_run(tmp_path / "a", "SineKAN", 0, 0.0)
    metrics = tmp_path / "a" / "metrics.jsonl"
    metrics.write_text(metrics.read_text().replace('"seed": 0', '"seed": 0, "device": "H9"'))
    text = analyze.results_table([str(tmp_path / "a")], paper_grid=True)
    tables = text.split("\n\n#### ")
    assert [t.splitlines()[0].strip("# ") for t in tables] == [
        "HumanoidStand",
        "HumanoidWalk",
        "HumanoidRun",
    ]
    rows = [r for r in text.splitlines() if r.startswith("| ") and r[2:5] not in ("mod", "---")]
    assert len(rows) == 16  # 3 tasks x (4 models + the MLP control) and Brax PPO on HumanoidWalk
    assert rows[0] == "| KAN |" + " not run yet |" * 7
    assert "| SineKAN | 50.0 | 50.0 | 1 | 5.00M | not recorded | not recorded | H9 |" in rows
    assert sum("not run yet" in row for row in rows) == 15


@pytest.mark.parametrize(
    "args, message",
    [
        (["table"], "table needs run directories (or --paper-grid)"),
        (["edges", "runs/x", "--top", "0"], "--top must be positive"),
        (["video", "runs/x", "--steps", "0"], "--steps, --width and --height must be positive"),
        (["plot", "runs/x", "--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_analysis_input_is_one_error_line_and_exit_2_as_in_training(args, message, capsys):
    try:
        code = analyze.main(args)
    except SystemExit as exit_info:  # argparse's own errors, as rpo_*.py's (OneLineParser)
        code = exit_info.code
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]


def test_docs_check_names_a_stale_table_and_changes_nothing(tmp_path, capsys):
    fake_run(tmp_path / "run", "KAN", 0, 0.0)
    page = tmp_path / "page.md"
    marker = f"<!-- table: --columns last {tmp_path / 'run'} -->"
    page.write_text(f"# A page\n\n{marker}\n| stale |\n<!-- end table -->\n")
    assert analyze.main(["docs", "--check", str(page)]) == 2
    assert "tables differ from the committed runs" in capsys.readouterr().err
    assert "| stale |" in page.read_text()
    assert analyze.main(["docs", str(page)]) == 0  # make tables: rewritten from the run
    assert "| KAN | 50.0 |" in page.read_text() and "| stale |" not in page.read_text()
    assert analyze.main(["docs", "--check", str(page)]) == 0


def test_make_tables_leaves_the_committed_docs_as_they_are(capsys):
    # every results table in the README and docs/ is what the committed runs give
    root = Path(analyze.__file__).parent
    pages = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    markers = sum(
        bool(analyze.TABLE_START.match(line))
        for page in pages
        for line in page.read_text().splitlines()
    )
    assert markers >= 10
    assert analyze.main(["docs", "--check", *map(str, pages)]) == 0, capsys.readouterr().err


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
