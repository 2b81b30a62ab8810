"""The analysis commands: what a researcher looks at after training.

    python analyze.py plot runs/a runs/b -o fig.png    eval return vs env steps
    python analyze.py table runs/a runs/b              last and peak return per task and model
    python analyze.py edges runs/a -o edges.png        the actor's first-layer edge functions
    python analyze.py video runs/a -o episode.mp4      one deterministic evaluation episode

A training run draws its own learning_curve.png and edges.png through common.py, so an rpo
file copied with common.py alone trains and writes its pictures; this file is the command
line on top (common never imports it). Every error is one `error:` line and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import importlib
import os
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

import common
from common import CheckpointError

# === Runs side by side: the plot and the results table =======================================

PAPER_MODELS = ("TruKAN-Fixed", "TruKAN-Learnable", "KAN", "SineKAN")


class Run(NamedTuple):
    config: dict  # config.json
    records: list[dict]  # metrics.jsonl


def run_setting(run_dir: str) -> str:
    """A run's setting: the folder holding its directory (results/STUDY/SETTING/CELL)."""
    return Path(run_dir).resolve().parent.name


def load_runs(run_dirs: list[str], by_setting: bool = False) -> dict[tuple[str, str], list[Run]]:
    """{(task, row): its runs} from run directories (common.run_records): the row is the
    model, or with by_setting "MODEL, SETTING" (run_setting)."""
    runs: dict[tuple[str, str], list[Run]] = {}
    for run_dir in run_dirs:
        config, records = common.run_records(run_dir)
        row = config.get("model", "?")
        if by_setting:
            row = f"{row}, {run_setting(run_dir)}"
        runs.setdefault((config.get("task", "?"), row), []).append(Run(config, records))
    return runs


def cell_curves(
    runs: dict[tuple[str, str], list[Run]], metric: str = "eval_return_mean"
) -> dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]]:
    """{(task, row): [(env_steps, metric) per run and seed]} from load_runs
    (common.seed_curves)."""
    return {
        key: [curve for run in runs_of_key for curve in common.seed_curves(run.records, metric)]
        for key, runs_of_key in runs.items()
    }


# What `plot --metric` can draw -> (the metrics record's key, its axis label). Besides the
# eval return, the training metrics a trainer logs with each evaluation: each the mean over the
# chunk before it.
METRICS = {
    # the rpo files evaluate the mean action; Brax PPO samples unless --deterministic-eval
    "eval_return": ("eval_return_mean", "eval episode return (RPO: mean action)"),
    "std": ("std", "policy std (mean over actions)"),
    "entropy": ("entropy", "policy entropy"),
    "approx_kl": ("approx_kl", "approx-KL"),
    "clip_fraction": ("clip_fraction", "clip fraction"),
    "explained_variance": ("explained_variance", "critic's explained variance"),
}


def task_order(task: str):
    order = list(common.HUMANOID_TASKS)
    return (order.index(task) if task in order else len(order), task)


def plot_runs(
    run_dirs: list[str], out: str, by_setting: bool = False, metric: str = "eval_return"
) -> None:
    """One panel per task, one curve per model (or per model and setting) of one of METRICS:
    common.draw_curve, the mean over seeds, shaded over their min-max, or over its episodes'
    for a one-seed eval return curve. A row whose records lack the metric is an error: Brax
    PPO's runs log no std, for one."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose from {', '.join(METRICS)}")
    key, ylabel = METRICS[metric]
    runs = load_runs(run_dirs, by_setting)
    curves = cell_curves(runs, key)
    for (task, row), seeds in curves.items():
        if not seeds:
            raise ValueError(f"the {row} runs on {task} record no {metric!r}")
    plt = common.pyplot()
    tasks = sorted({task for task, _ in curves}, key=task_order)
    rows_of = {
        task: sorted(row for curve_task, row in curves if curve_task == task) for task in tasks
    }
    # a row keeps its colour in every panel, also where some panel lacks a row
    colors = {row: f"C{i % 10}" for i, row in enumerate(sorted({row for _, row in curves}))}
    legend_below = common.legend_room(max(len(rows) for rows in rows_of.values()))
    fig, axes = plt.subplots(
        1, len(tasks), figsize=(5 * len(tasks), 4 + legend_below), squeeze=False
    )
    for ax, task in zip(axes[0], tasks, strict=True):
        rows = rows_of[task]
        for row in rows:
            records = runs[(task, row)][0].records if metric == "eval_return" else None
            common.draw_curve(ax, row, curves[(task, row)], records, colors[row])
        title = common.panel_title(task)
        if len(rows) == 1:
            title = common.panel_title(task, rows[0], len(curves[(task, rows[0])]))
        common.finish_axes(ax, title, ylabel)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def mean_and_range(values: list[float]) -> str:
    mean = f"{np.mean(values):.1f}"
    return mean if len(values) == 1 else f"{mean} ({min(values):.1f} - {max(values):.1f})"


def train_rate(runs: list[Run]) -> str:
    """Median over eval intervals of env steps per training second (all seeds a program
    trains together; for Brax PPO, one seed per program, the rate brax_ppo.py logs)."""
    rates = []
    for run in runs:
        seeds = len({r["seed"] for r in run.records})
        by_step = {r["env_steps"]: r for r in run.records}  # the seeds of one eval share its timing
        previous = 0
        for steps, record in sorted(by_step.items()):
            if record.get("train_seconds"):
                rates.append(seeds * (steps - previous) / record["train_seconds"])
            elif "train_seconds" not in record and record.get("sps") and steps:
                rates.append(record["sps"])
            previous = steps
    return f"{np.median(rates):,.0f}" if rates else "not recorded"


def wall_time(runs: list[Run]) -> str:
    """Compile, training and evaluation of every seed: the programs' wall times summed."""
    times = [
        max(r["wall_time"] for r in run.records)
        for run in runs
        if all("wall_time" in r for r in run.records)
    ]
    return common.format_seconds(sum(times)) if len(times) == len(runs) else "not recorded"


def run_cards(runs: list[Run]) -> str:
    """The devices named in these runs' metrics records, joined (older runs name none)."""
    return " + ".join(sorted({r["device"] for run in runs for r in run.records if "device" in r}))


def run_commit(config: dict) -> str:
    """The short commit a run's config.json records (+dirty where its tracked files had
    changes), or "not recorded" for a run older than the provenance block."""
    source = config.get("provenance", {})
    commit = source.get("commit", "not recorded")
    if len(commit) == 40:
        commit = commit[:7] + ("+dirty" if source.get("dirty") else "")
    return commit


def median_of(name: str, runs: list[Run]) -> str:
    """The median over every chunk of every seed (and action, for a per-action metric) of a
    logged training metric."""
    values = [r[name] for run in runs for r in run.records if r["env_steps"] > 0 and name in r]
    return f"{np.median(values):.3g}" if values else "not recorded"


def at_the_end(name: str, runs: list[Run]) -> str:
    """A logged training metric at each seed's last chunk, mean over the seeds (and actions)."""
    values = []
    for run in runs:
        last = max(r["env_steps"] for r in run.records)
        values += [r[name] for r in run.records if r["env_steps"] == last and name in r]
    return f"{np.mean(values):.2f}" if values else "not recorded"


def returns_at(seeds: list[tuple[np.ndarray, np.ndarray]]) -> tuple[list[float], list[float]]:
    """(last, peak) eval return of each seed, at and up to the last eval every seed has."""
    length = len(common.aggregate(seeds)[0])
    last = [returns[length - 1] for _, returns in seeds]
    peak = [returns[:length].max() for _, returns in seeds]
    return last, peak


# The columns `table` can show: name -> (header, text of a cell from its seeds' curves and runs).
COLUMNS = {
    "last": ("last eval return", lambda seeds, runs: mean_and_range(returns_at(seeds)[0])),
    "peak": ("peak eval return", lambda seeds, runs: mean_and_range(returns_at(seeds)[1])),
    "seeds": ("seeds", lambda seeds, runs: str(len(seeds))),
    "steps": ("steps reached", lambda seeds, runs: f"{common.aggregate(seeds)[0][-1] / 1e6:.2f}M"),
    "sps": ("train steps/s", lambda seeds, runs: train_rate(runs)),
    "wall": ("wall time", lambda seeds, runs: wall_time(runs)),
    "card": ("card", lambda seeds, runs: run_cards(runs) or "not recorded"),
    "commit": (
        "commit",
        lambda seeds, runs: " + ".join(sorted({run_commit(r.config) for r in runs})),
    ),
    "kl": ("approx-KL (median)", lambda seeds, runs: median_of("approx_kl", runs)),
    "kl-first": (
        "KL after one pass (median)",
        lambda seeds, runs: median_of("kl_first_epoch", runs),
    ),
    "kl-last": (
        "KL after the update (median)",
        lambda seeds, runs: median_of("kl_last_epoch", runs),
    ),
    "clip": ("clip fraction (median)", lambda seeds, runs: median_of("clip_fraction", runs)),
    "entropy": ("entropy at the end", lambda seeds, runs: at_the_end("entropy", runs)),
    "std": ("std at the end (mean over actions)", lambda seeds, runs: at_the_end("std", runs)),
    "std-push": ("std push (median)", lambda seeds, runs: median_of("std_push", runs)),
}
DEFAULT_COLUMNS = ("last", "peak", "seeds", "steps", "sps", "wall", "card")


def results_table(
    run_dirs: list[str],
    paper_grid: bool = False,
    columns: tuple[str, ...] = DEFAULT_COLUMNS,
    by_setting: bool = False,
) -> str:
    """A markdown table per task, a row per model (or per model and setting): the COLUMNS
    asked for, by default the eval return at the last eval and at each seed's peak (mean over
    seeds, min - max over them), seeds, steps reached (at which every seed has an eval),
    training steps/s, wall time and the cards that ran it. With paper_grid, the paper's cells
    that have no run say "not run yet"."""
    unknown = [name for name in columns if name not in COLUMNS]
    if unknown:
        raise ValueError(
            f"unknown column(s) {', '.join(unknown)}; choose from {', '.join(COLUMNS)}"
        )
    runs = load_runs(run_dirs, by_setting)
    curves = cell_curves(runs)
    cells = set(curves)
    if paper_grid:
        cells |= {(task, model) for task in common.HUMANOID_TASKS for model in PAPER_MODELS}
        cells |= {(task, "MLP") for task in common.HUMANOID_TASKS}  # rpo_mlp.py: our control
        cells.add(("walk", "Brax-PPO"))  # brax_ppo.py: Playground's own PPO on HumanoidWalk
    first = "model, setting" if by_setting else "model"
    tables = []
    for task in sorted({task for task, _ in cells}, key=task_order):
        headers = [first] + [COLUMNS[name][0] for name in columns]
        lines = [
            f"#### {common.HUMANOID_TASKS.get(task, task)}",
            "",
            "| " + " | ".join(headers) + " |",
            "| --- |" + " --- |" * len(columns),
        ]
        for row in sorted(row for cell_task, row in cells if cell_task == task):
            if (task, row) not in curves:
                lines.append(f"| {row} |{' not run yet |' * len(columns)}")
                continue
            texts = [COLUMNS[name][1](curves[(task, row)], runs[(task, row)]) for name in columns]
            lines.append("| " + " | ".join([row] + texts) + " |")
        tables.append("\n".join(lines))
    return "\n\n".join(tables)


# === The docs' tables: regenerated from the committed runs =================================
# A table in a markdown file sits between `<!-- table: ARGS -->` and `<!-- end table -->`;
# `analyze.py docs FILE ...` (make tables) replaces what is between them with the output of
# `analyze.py table ARGS`, its paths relative to the repository, globs expanded in sorted order.

TABLE_START = re.compile(r"^<!-- table: (.+) -->$")
TABLE_END = "<!-- end table -->"


def table_for(args_text: str, root: Path) -> str:
    """The output of `analyze.py table ARGS` run from root."""
    words = []
    for word in shlex.split(args_text):
        if glob.has_magic(word):
            matches = sorted(str(p.relative_to(root)) for p in root.glob(word))
            if not matches:
                raise ValueError(f"{word} in a table marker matches no run directory")
            words += matches
        else:
            words.append(word)
    args = make_parser().parse_args(["table", *words])
    here = Path.cwd()
    try:  # the run directories are relative to the repository, as in the markers
        os.chdir(root)
        return table_command(args)
    finally:
        os.chdir(here)


def regenerate_tables(text: str, root: Path) -> str:
    """text with every marked table rebuilt from the runs under root."""
    lines = text.split("\n")
    out = []
    i = 0
    while i < len(lines):
        out.append(lines[i])
        start = TABLE_START.match(lines[i])
        i += 1
        if not start:
            continue
        end = next((j for j in range(i, len(lines)) if lines[j] == TABLE_END), None)
        if end is None:
            raise ValueError(f"a table marker ({start.group(1)}) has no {TABLE_END} line")
        out += [table_for(start.group(1), root), TABLE_END]
        i = end + 1
    return "\n".join(out)


def docs_command(args: argparse.Namespace) -> str:
    root = Path(__file__).resolve().parent
    stale = []
    for name in args.files:
        path = Path(name)
        if not path.exists():
            raise FileNotFoundError(f"{path} not found")
        old = path.read_text()
        new = regenerate_tables(old, root)
        if new != old:
            stale.append(str(path))
            if not args.check:
                path.write_text(new)
    if args.check and stale:
        raise ValueError(
            f"tables differ from the committed runs in {', '.join(stale)} (run make tables)"
        )
    verb = "would change" if args.check else "rewrote"
    return f"{verb} {len(stale)} of {len(args.files)} file(s)" + (
        f": {', '.join(stale)}" if stale else ""
    )


# === A trained run: its rpo file, its checkpoint, its last evaluation episode ================


def run_module(run_dir: Path):
    """The rpo_*.py module that wrote a run directory (config.json names it)."""
    config = common.read_run_config(run_dir)
    if config.get("algorithm") is None:
        raise CheckpointError(f"{run_dir / 'config.json'} does not name the rpo file that wrote it")
    return importlib.import_module(config["algorithm"])


def load_trained(run_dir: str | Path, **overrides) -> tuple[Any, Any, int]:
    """(trainer, runner, env steps) of a run directory's checkpoint, the runner's env states
    left as shapes (only the parameters and statistics are read). `overrides` replace flags
    that only shape the rebuilt trainer (num_eval_envs)."""
    run_dir = Path(run_dir)
    module = run_module(run_dir)
    cfg, saved_model = common.resume_config(module.Config, run_dir, {})
    trainer = module.make_train(dataclasses.replace(cfg, **overrides))
    like = jax.eval_shape(lambda: common.init_runners(trainer))
    runner, meta = common.load_run_checkpoint(run_dir, like, saved_model)
    return trainer, runner, meta["env_steps"]


def evaluation_episode(trainer: Any, runner: Any, env_steps: int) -> dict:
    """Seed 0's episode of the evaluation at env_steps, as the run recorded it (the run's
    evaluation keys, all seeds evaluated together): obs, qpos, length."""

    def evaluate(params, stats, keys):
        return trainer.evaluate(runner._replace(params=params, obs_stats=stats), keys)

    keys = common.eval_keys(trainer.cfg, env_steps // common.steps_per_chunk(trainer.cfg))
    stats = jax.jit(jax.vmap(evaluate))(runner.params, runner.obs_stats, keys)
    return common.seed_slice(jax.device_get(stats["episode"]))


# === Rendering ===============================================================================


def render_frames(
    trainer: Any, qpos: np.ndarray, width: int, height: int, camera: int | str
) -> list[np.ndarray]:
    """RGB frames of the env's model at each qpos, printing frames done and frames/s."""
    import mujoco

    model = trainer.env.env.mj_model
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    data = mujoco.MjData(model)
    frames = []
    start = time.time()
    with mujoco.Renderer(model, height, width) as renderer:
        for n, q in enumerate(qpos, 1):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render())
            if n % 100 == 0 or n == len(qpos):
                print(
                    f"rendered {n}/{len(qpos)} frames, {n / (time.time() - start):.1f} frames/s",
                    flush=True,
                )
    return frames


def write_video(frames: list[np.ndarray], out: Path, fps: float) -> Path:
    """mp4 through ffmpeg (on PATH, or imageio-ffmpeg's); a gif beside it where there is none."""
    import shutil
    import subprocess

    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        try:
            import imageio_ffmpeg

            ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            ffmpeg = None
    if ffmpeg is None or out.suffix == ".gif":
        from PIL import Image

        out = out.with_suffix(".gif")
        images = [Image.fromarray(f) for f in frames]
        images[0].save(
            out,
            save_all=True,
            append_images=images[1:],
            loop=0,
            duration=max(20, round(1000 / fps)),
        )
        return out
    height, width, _ = frames[0].shape
    command = [
        ffmpeg,
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{width}x{height}",
        "-r",
        f"{fps:g}",
        "-i",
        "-",
        "-pix_fmt",
        "yuv420p",
        "-vcodec",
        "libx264",
        str(out),
    ]
    subprocess.run(command, input=np.stack(frames).tobytes(), check=True)
    return out


# === The command line ========================================================================


def plot_command(args: argparse.Namespace) -> str:
    plot_runs(args.run_dirs, args.out, args.by_setting, args.metric)
    return f"wrote {args.out}"


def table_command(args: argparse.Namespace) -> str:
    if not (args.run_dirs or args.paper_grid):
        raise ValueError("table needs run directories (or --paper-grid)")
    columns = tuple(args.columns.split(",")) if args.columns else DEFAULT_COLUMNS
    return results_table(args.run_dirs, args.paper_grid, columns, args.by_setting)


def edges_command(args: argparse.Namespace) -> str:
    if args.top < 1:
        raise ValueError(f"--top must be positive, got {args.top}")
    module = run_module(Path(args.run_dir))
    if not hasattr(module, "edge_functions"):
        raise CheckpointError(
            f"{args.run_dir} is a {module.__name__}.py run: its network has "
            "no edge functions to draw (an MLP's units are not univariate)"
        )
    trainer, runner, env_steps = load_trained(args.run_dir)
    common.write_edges(
        module,
        trainer,
        common.seed_slice(runner.params),
        common.seed_slice(runner.obs_stats),
        evaluation_episode(trainer, runner, env_steps),
        args.out,
        args.top,
    )
    return f"wrote {args.out}"


def video_command(args: argparse.Namespace) -> str:
    if min(args.steps, args.width, args.height) < 1:
        raise ValueError("--steps, --width and --height must be positive")
    if args.width % 2 or args.height % 2:
        raise ValueError(
            f"--width and --height must be even (H.264), got {args.width}x{args.height}"
        )
    trainer, runner, env_steps = load_trained(args.run_dir)
    episode = evaluation_episode(trainer, runner, env_steps)
    qpos = episode["qpos"][: max(min(int(episode["length"]), args.steps), 1)]
    camera = args.camera
    if camera is None:  # the model's first camera (DM Control's track the body), else free
        camera = 0 if trainer.env.env.mj_model.ncam else -1
    elif camera.lstrip("-").isdigit():
        camera = int(camera)
    frames = render_frames(trainer, qpos, args.width, args.height, camera)
    written = write_video(frames, Path(args.out), 1.0 / trainer.env.env.dt)
    return f"wrote {written} ({len(frames)} frames, {args.width}x{args.height})"


def make_parser() -> argparse.ArgumentParser:
    parser = common.OneLineParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    plot = commands.add_parser("plot", help="eval return vs env steps from run directories")
    plot.add_argument(
        "run_dirs", nargs="+", help="run directories with config.json and metrics.jsonl"
    )
    plot.add_argument("-o", "--out", default="fig.png", help="output PNG (default fig.png)")
    plot.add_argument(
        "--by-setting",
        action="store_true",
        help="a curve per model and setting (the folder holding a run directory)",
    )
    plot.add_argument(
        "--metric",
        default="eval_return",
        choices=METRICS,
        help="what to draw against env steps: the eval return (default) or a training metric, "
        "each point the mean over the chunk before that evaluation",
    )
    plot.set_defaults(run=plot_command)
    table = commands.add_parser("table", help="markdown table of last and peak eval return")
    table.add_argument(
        "run_dirs", nargs="*", help="run directories with config.json and metrics.jsonl"
    )
    table.add_argument(
        "--paper-grid",
        action="store_true",
        help="also list the paper's tasks x models that have no run (not run yet)",
    )
    table.add_argument(
        "--columns",
        default=None,
        help="comma-separated columns: "
        + ", ".join(COLUMNS)
        + " (default "
        + ",".join(DEFAULT_COLUMNS)
        + "; commit: the runs' commits)",
    )
    table.add_argument(
        "--by-setting",
        action="store_true",
        help="a row per model and setting, the setting being the folder that "
        "holds a run directory (results/STUDY/SETTING/CELL)",
    )
    table.set_defaults(run=table_command)
    edges = commands.add_parser(
        "edges", help="the actor's first-layer edge functions of a run (KAN models) as a PNG"
    )
    edges.add_argument("run_dir", help="run directory with config.json and checkpoint.npz")
    edges.add_argument("-o", "--out", default="edges.png", help="output PNG (default edges.png)")
    edges.add_argument("--top", type=int, default=16, help="edges to draw, most important first")
    edges.set_defaults(run=edges_command)
    docs = commands.add_parser(
        "docs",
        help="rebuild the tables marked in markdown files from the committed runs (make tables)",
    )
    docs.add_argument("files", nargs="+", help="markdown files (README.md docs/*.md)")
    docs.add_argument(
        "--check",
        action="store_true",
        help="change nothing; exit 2 if a table differs from what the runs give",
    )
    docs.set_defaults(run=docs_command)
    video = commands.add_parser("video", help="render one deterministic evaluation episode")
    video.add_argument("run_dir", help="run directory with config.json and checkpoint.npz")
    video.add_argument(
        "-o",
        "--out",
        default="episode.mp4",
        help="output .mp4 (.gif where no ffmpeg is found, or if asked for)",
    )
    video.add_argument(
        "--steps", type=int, default=common.EPISODE_LENGTH, help="env steps to render"
    )
    video.add_argument("--width", type=int, default=480, help="frame width (even)")
    video.add_argument("--height", type=int, default=360, help="frame height (even)")
    video.add_argument(
        "--camera",
        default=None,
        help="camera name or id (default: the model's first camera, else free)",
    )
    video.set_defaults(run=video_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        print(args.run(args))
    except common.CLI_ERRORS as err:
        return common.report_error(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())
