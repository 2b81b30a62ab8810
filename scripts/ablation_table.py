"""The ablation's table (docs/tuning.md): a row per setting, a column per task, each cell the
last eval return (mean over seeds, min - max) and the mean of the seeds' peaks.

    python scripts/ablation_table.py            # every setting under results/ablation

The paper setting is the committed CPU grid (results/cpu, --perturb update), the brax and
tuned settings results/cpu-brax and results/cpu-tuned where they have the model (make
reproduce-cpu PRESET=...), else results/ablation/SETTING; the Brax PPO row is its committed
cells (results/cpu/brax_ppo-*); a cell without a run says "not run yet".
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import analyze  # noqa: E402
import common  # noqa: E402

TASKS = ("PointMass", "CartpoleSwingup", "WalkerWalk")
MODELS = {
    "mlp": "MLP",
    "trukan-fixed": "TruKAN-Fixed",
    "trukan-learnable": "TruKAN-Learnable",
    "kan": "KAN",
    "sinekan": "SineKAN",
}
REFERENCE = {
    "paper": ROOT / "results/cpu",
    "brax": ROOT / "results/cpu-brax",
    "tuned": ROOT / "results/cpu-tuned",
}


def seed_curves_of(run_dirs: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(env_steps, eval returns) of every seed of these runs, all of one model and task."""
    return next(iter(analyze.cell_curves(analyze.load_runs(run_dirs)).values()))


def cell(run_dir: Path) -> str:
    if not (run_dir / "metrics.jsonl").exists():
        return "not run yet"
    seeds = seed_curves_of([str(run_dir)])
    steps = common.aggregate(seeds)[0]
    last = [returns[len(steps) - 1] for _, returns in seeds]
    peak = [returns[: len(steps)].max() for _, returns in seeds]
    if steps[-1] < 307_200:
        return f"unfinished ({steps[-1] / 1e6:.2f}M)"
    return f"{np.mean(last):.1f} ({min(last):.1f} - {max(last):.1f}) / {np.mean(peak):.1f}"


def cell_dir(setting: str, cell_name: str) -> Path:
    """A setting's cell: in its grid's directory where that has it, else in the ablation's."""
    grid = REFERENCE.get(setting)
    if grid is not None and (grid / cell_name).exists():
        return grid / cell_name
    return ROOT / "results/ablation" / setting / cell_name


def main() -> int:
    ablation = ROOT / "results/ablation"
    settings = ["paper"] + sorted(p.name for p in ablation.glob("paper+*"))
    settings += ["brax"] + sorted(p.name for p in ablation.glob("brax[+-]*")) + ["tuned"]
    settings += sorted(p.name for p in ablation.glob("tuned[+-]*"))
    header = "| setting | " + " | ".join(TASKS) + " |\n| --- |" + " --- |" * len(TASKS)
    brax = []
    for task in TASKS:
        dirs = sorted(str(p) for p in (ROOT / "results/cpu").glob(f"brax_ppo-{task}-s*"))
        brax.append(cell_of_runs(dirs) if dirs else "not run yet")
    for key, model in MODELS.items():
        print(f"#### {model}\n\n{header}")
        print("| Brax PPO (reference) | " + " | ".join(brax) + " |")
        for setting in settings:
            cells = [cell(cell_dir(setting, f"{key}-{task}")) for task in TASKS]
            if any(c != "not run yet" for c in cells):
                print(f"| {setting} | " + " | ".join(cells) + " |")
        print()
    return 0


def cell_of_runs(run_dirs: list[str]) -> str:
    seeds = seed_curves_of(run_dirs)
    last = [returns[-1] for _, returns in seeds]
    peak = [returns.max() for _, returns in seeds]
    return f"{np.mean(last):.1f} ({min(last):.1f} - {max(last):.1f}) / {np.mean(peak):.1f}"


if __name__ == "__main__":
    sys.exit(main())
