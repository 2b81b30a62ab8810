"""Train the cells of a study: settings (flags on top of a size) x models x tasks.

    python scripts/study.py trust-region                   # every setting, model and task
    python scripts/study.py trust-region tuned+kl0.03 --models mlp --tasks WalkerWalk
    python scripts/study.py trust-region --jobs 2          # two cells side by side
    python scripts/study.py trust-region --first-seed 3    # seeds 3-5, cells named ...-s3
    python scripts/study.py trust-region --dry-run         # print each cell's command

Each cell is results/STUDY/SETTING/MODEL-TASK[-sN] (config.json, metrics.jsonl; its
checkpoint is not committed). A finished cell is skipped, an unfinished one resumed from its
checkpoint, so a study stopped at any point is continued by running the same command (on
SIGTERM the running cells stop after their chunk, checkpointed, and no other starts); an
unfinished cell with evaluations but no checkpoint (a fresh clone's) is refused, not wiped. A cell
is one program, by default at the CPU grid's size (3 seeds, 64 envs, 16 eval episodes every
61,440 steps, 307,200 steps). Its table:
python analyze.py table --by-setting results/STUDY/*/*
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
# The CPU grid's size: 3 seeds in one program, 64 envs, 16 eval episodes every 61,440 steps,
# 307,200 steps.
GRID_SIZE = "--num-seeds 3 --num-envs 64 --num-eval-envs 16 --eval-every 61440 --total-steps 307200"
TASKS = ("PointMass", "CartpoleSwingup", "WalkerWalk")
MODELS = {
    "trukan-fixed": "rpo_trukan.py",
    "trukan-learnable": "rpo_trukan.py --learnable-knots",
    "kan": "rpo_kan.py",
    "sinekan": "rpo_sinekan.py",
    "mlp": "rpo_mlp.py",
}


class Only(NamedTuple):
    """A setting's flags where it applies to some of its study's models and tasks only."""

    flags: str
    models: tuple[str, ...] | None = None  # None: the study's
    tasks: tuple[str, ...] | None = None


class Study(NamedTuple):
    settings: dict[str, str | Only]  # setting -> its flags
    models: tuple[str, ...] = ("trukan-fixed", "mlp")
    tasks: tuple[str, ...] = TASKS
    size: str = GRID_SIZE


def setting_cells(study: Study, setting: str) -> tuple[str, tuple[str, ...], tuple[str, ...]]:
    """(flags, models, tasks) of one setting of a study."""
    value = study.settings[setting]
    if isinstance(value, str):
        return value, study.models, study.tasks
    return value.flags, value.models or study.models, value.tasks or study.tasks


TRUKAN = ("trukan-fixed",)
MLP = ("mlp",)
SINEKAN = ("sinekan",)
KANS = tuple(model for model in MODELS if model != "mlp")
POINTMASS = ("PointMass",)
TWO_TASKS = ("PointMass", "CartpoleSwingup")
SQUASH_MODELS = ("trukan-fixed", "kan")
SQUASH_TASKS = ("WalkerWalk", "PointMass")
HUMANOIDS = ("stand", "walk", "run")


STUDIES = {
    # One setting changed at a time from a preset (paper: its grid is results/cpu-paper, brax:
    # results/cpu-brax, tuned: results/cpu-tuned), in the grid's placement of the perturbation.
    "ablation": Study(
        {
            "paper+gamma": Only("--gamma 0.995", tasks=TWO_TASKS),
            "paper+steps": Only("--accumulate 1", tasks=TWO_TASKS),  # 4x the AdamW steps
            "paper+ent": Only("--ent-coef 0.01", tasks=TWO_TASKS),
            "paper+gamma+steps+ent": Only(
                "--gamma 0.995 --accumulate 1 --ent-coef 0.01", tasks=POINTMASS
            ),
            "paper+no-ln": Only("--norm none", TRUKAN, POINTMASS),
            "paper+no-input-ln": Only("--norm layernorm-hidden", TRUKAN, TWO_TASKS),
            "brax": Only("--preset brax", TRUKAN, TWO_TASKS),
            "brax+no-input-ln": Only("--preset brax --norm layernorm-hidden", TRUKAN, TWO_TASKS),
            # the MLP with its own two layers of --hidden, and with one of Brax PPO's networks
            "brax+our-widths": Only("--preset brax --widths hidden", MLP),
            "brax+our-policy-widths": Only("--preset brax --widths brax-value", MLP, POINTMASS),
            "brax+our-value-widths": Only("--preset brax --widths brax-policy", MLP, POINTMASS),
            "tuned+unbounded-mean": Only(
                "--preset tuned --no-tanh-mean", ("trukan-fixed", "trukan-learnable", "kan")
            ),
            "tuned+tanh-mean": Only("--preset tuned --tanh-mean", MLP, POINTMASS),
            "tuned+freq-reference": Only("--preset tuned --freq-init reference", SINEKAN),
            "tuned+freq-g": Only("--preset tuned --freq-init g", SINEKAN, POINTMASS),
            "tuned+freq-g+kl": Only(
                "--preset tuned --freq-init g --target-kl 0.05", SINEKAN, POINTMASS
            ),
            "tuned+freq-g+lr3e-4": Only(
                "--preset tuned --freq-init g --learning-rate 3e-4", SINEKAN, POINTMASS
            ),
            "tuned+freq-g+lr5e-4": Only(
                "--preset tuned --freq-init g --learning-rate 5e-4", SINEKAN, POINTMASS
            ),
        },
        size=GRID_SIZE + " --perturb update",
    ),
    # PPO's trust region at the tuned schedule (16 passes over 1,920 samples at lr 1e-3)
    "trust-region": Study(
        {
            "tuned": "--preset tuned",
            "tuned+kl0.03": "--preset tuned --target-kl 0.03",
            # 4x the data per batch, 4 passes over it: each sample fitted 4 times, not 16, in
            # minibatches of the same 960 samples (so 4x fewer AdamW steps per env step)
            "tuned+batch4x": "--preset tuned --unroll-length 120 --update-epochs 4 "
            "--num-minibatches 8",
            "tuned+clip-each0.5": "--preset tuned --max-grad-norm 0.5 --clip-grads per-network",
            "tuned+policy-lr0.3": "--preset tuned --policy-lr-scale 0.3",
            "tuned+policy-lr0.1": "--preset tuned --policy-lr-scale 0.1",
        }
    ),
    # RPO's perturbation at the tuned schedule (whose zeta is 0: the tuned grid is the
    # reference), in the grid's placement and in the paper's with the std floored at zeta
    "rpo": Study(
        {
            **{
                f"tuned+zeta{zeta}": f"--preset tuned --zeta {zeta} --perturb update"
                for zeta in (0.1, 0.2, 0.05)
            },
            **{
                f"tuned+zeta{zeta}+rollout": f"--preset tuned --zeta {zeta} --perturb rollout "
                f"--min-std {zeta}"
                for zeta in (0.1, 0.2, 0.05)
            },
            # the paper's placement with the std free to fall below zeta: the collapse the floor
            # prevents
            "tuned+zeta0.1+rollout+no-floor": "--preset tuned --zeta 0.1 --perturb rollout "
            "--min-std 0.001",
        },
        models=tuple(MODELS),
    ),
    # What drives the policy's std up on the grid's 6-D task, from tuned (its own cells are the
    # trust-region study's tuned, RPO's z in the loss the rpo study's)
    "std": Study(
        {
            "tuned+ent0": "--preset tuned --ent-coef 0",  # no entropy bonus
            # no clip: Brax PPO's squash; and without tuned's tanh of the KANs' mean, under the
            # squash a second tanh. Also on PointMass and for KAN, whose seeds an unbounded mean
            # lost under the clip (tuning.md)
            "tuned+squash": Only("--preset tuned --squash tanh", SQUASH_MODELS, SQUASH_TASKS),
            "tuned+squash+free-mean": Only(
                "--preset tuned --squash tanh --no-tanh-mean", SQUASH_MODELS, SQUASH_TASKS
            ),
            "tuned+softplus": "--preset tuned --std-param softplus",  # no upper bound
            "tuned+raw-adv": "--preset tuned --no-normalize-advantages",
        },
        models=TRUKAN,
        tasks=("WalkerWalk",),
    ),
    # Whether WalkerWalk shows the humanoid's gap at tuned+squash (there the MLP leads every KAN;
    # on WalkerWalk it does at tuned, 372 against 136-189): the MLP at tuned+squash (TruKAN-
    # Fixed's and KAN's cells there are the std study's), and TruKAN-Fixed with LayerNorm before
    # its hidden layers (tuned bounds each input by a tanh) or with 3x the policy's learning rate
    "kan-gap": Study(
        {
            "tuned+squash": Only("--preset tuned --squash tanh", MLP),
            "tuned+squash+ln-hidden": "--preset tuned --squash tanh --norm layernorm-hidden",
            "tuned+squash+policy-lr3": "--preset tuned --squash tanh --policy-lr-scale 3",
        },
        models=TRUKAN,
        tasks=("WalkerWalk",),
    ),
    # The humanoid at the paper's size on a GPU (4096 envs, 128 eval episodes, 32M steps), one
    # seed a cell, evaluated every 2M, eight evaluations in one program: on an H100 one alone
    # costs 0.84x the training of 2M steps, one of eight 0.12x (docs/performance.md)
    "humanoid-gpu": Study(
        {
            "paper": "--preset paper",  # the std floored at walk's zeta, 0.1
            "paper+no-floor": "--preset paper --min-std 0.001",  # free to fall below zeta
            "tuned": "--preset tuned",
            # Brax PPO's tanh-squashed Gaussian, the setting whose std stays off its bound on
            # TruKAN-Fixed, for every model and humanoid
            "tuned+squash": Only("--preset tuned --squash tanh", tuple(MODELS), HUMANOIDS),
            # the KANs' mean without tuned's tanh, which under the squash is a second one: a
            # mean action of at most tanh(1) = 0.762 (the MLP's is not bounded)
            "tuned+squash+free-mean": Only("--preset tuned --squash tanh --no-tanh-mean", KANS),
        },
        models=TRUKAN,
        tasks=("walk",),
        size="--num-seeds 1 --eval-every 2000000 --total-steps 32000000 --eval-batch 8",
    ),
}


def cell_command(
    results: Path, study: str, setting: str, model: str, task: str, first_seed: int
) -> tuple[Path, list[str]]:
    """(the cell's directory, the command that trains it from scratch)."""
    name = f"{model}-{task}" + (f"-s{first_seed}" if first_seed else "")
    run_dir = results / study / setting / name
    size = STUDIES[study].size
    flags = setting_cells(STUDIES[study], setting)[0]
    command = [sys.executable, *shlex.split(MODELS[model]), "--task", task, *shlex.split(size)]
    command += ["--seed", str(first_seed), *shlex.split(flags)]
    command += ["--run-dir", str(run_dir)]
    return run_dir, command


def finished(run_dir: Path) -> bool:
    """Whether the cell's last record reached the total steps its config.json asks for."""
    metrics, config = run_dir / "metrics.jsonl", run_dir / "config.json"
    if not (metrics.exists() and config.exists()):
        return False
    lines = metrics.read_text().splitlines()
    total = json.loads(config.read_text())["total_steps"]
    return bool(lines) and json.loads(lines[-1])["env_steps"] >= total


class RunningCells:
    """The cells' trainer processes while they run. A SIGTERM to the study (a time limit,
    scancel) goes on to each of them, which stops after the chunk it trains with its
    evaluations checkpointed (common.StopOnSigterm); the study starts no cell after it."""

    def __init__(self):
        self.processes: set[subprocess.Popen] = set()
        self.stopping = False

    def stop(self, signum: int, frame) -> None:
        self.stopping = True
        for process in list(self.processes):  # list(): one step under the GIL
            process.send_signal(signal.SIGTERM)


CELLS = RunningCells()
STOPPED = 128 + signal.SIGTERM  # a shell's status for a process that SIGTERM ended


def train_cell(run_dir: Path, command: list[str], cells: RunningCells = CELLS) -> int:
    """Train (or resume) one cell, each line it prints prefixed with its name; 143 unstarted
    once the study is stopping."""
    if cells.stopping:
        return STOPPED
    if finished(run_dir):
        print(f"{run_dir}: finished", flush=True)
        return 0
    metrics = run_dir / "metrics.jsonl"
    if (run_dir / "checkpoint.npz").exists():
        command = [command[0], command[1], "--resume", str(run_dir)]
    elif metrics.exists() and metrics.read_text().strip():  # committed results, say
        print(
            f"error: {run_dir} holds evaluations but no checkpoint to resume from; "
            "move it away to train the cell anew",
            file=sys.stderr,
            flush=True,
        )
        return 2
    elif run_dir.exists():  # a start that died before its first evaluation
        for path in run_dir.iterdir():
            path.unlink()
    label = "/".join(run_dir.parts[-3:])
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "JAX_COMPILATION_CACHE_DIR": str(ROOT / ".jax_cache"),
    }
    with subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    ) as process:
        cells.processes.add(process)
        if cells.stopping:  # a SIGTERM between the check above and the line before
            process.send_signal(signal.SIGTERM)
        for line in process.stdout:
            print(f"{label}: {line}", end="", flush=True)
    cells.processes.discard(process)
    return process.returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("study", choices=sorted(STUDIES))
    parser.add_argument("settings", nargs="*", help="default: every setting of the study")
    parser.add_argument(
        "--models", nargs="+", choices=sorted(MODELS), help="default: the study's models"
    )
    parser.add_argument("--tasks", nargs="+", help="default: the study's tasks")
    parser.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="each cell's first seed: it trains the study's --num-seeds from there (3 on the CPU "
        "studies, 1 on humanoid-gpu); cells are named -sN when N > 0",
    )
    parser.add_argument("--jobs", type=int, default=1, help="cells trained side by side")
    parser.add_argument(
        "--results", type=Path, default=ROOT / "results", help="where the study's directory goes"
    )
    parser.add_argument("--dry-run", action="store_true", help="print the commands, train nothing")
    args = parser.parse_intermixed_args(argv)  # settings may follow the options
    study = STUDIES[args.study]
    unknown = [s for s in args.settings if s not in study.settings]
    if unknown:
        parser.error(
            f"unknown setting(s) {', '.join(unknown)} of {args.study}: {', '.join(study.settings)}"
        )
    cells = []
    for setting in args.settings or study.settings:
        _, models, tasks = setting_cells(study, setting)
        for task in args.tasks or tasks:
            for model in args.models or models:
                cells.append(
                    cell_command(
                        args.results.resolve(), args.study, setting, model, task, args.first_seed
                    )
                )
    if args.dry_run:
        for _, command in cells:
            print(shlex.join(command[1:]))
        return 0
    signal.signal(signal.SIGTERM, CELLS.stop)
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        codes = list(pool.map(lambda cell: train_cell(*cell), cells))
    if CELLS.stopping:
        print(
            "stopped: SIGTERM: the running cells stopped after their chunk with a checkpoint "
            "(or while compiling, with nothing to lose); the same command continues",
            file=sys.stderr,
        )
        return STOPPED
    failed = [str(run_dir) for (run_dir, _), code in zip(cells, codes, strict=True) if code]
    if failed:
        print(f"error: {len(failed)} cell(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
