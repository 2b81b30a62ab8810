"""PointMass over six seeds (docs/tuning.md): a row per setting, its last eval return on
seeds 0-2 (the grid's and the ablation's cells), on seeds 3-5 (results/pointmass-seeds) and
on all six (mean, min - max over the seeds).

    python scripts/seeds_table.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from ablation_table import seed_curves_of

ROOT = Path(__file__).resolve().parents[1]

SEEDS = ROOT / "results/pointmass-seeds"
# setting: (its run dirs for seeds 0-2, for seeds 3-5), None where not run; "tanh, FLAGS" is
# `--preset brax --activation tanh FLAGS` (these ran before the brax preset set SiLU);
# "reference init, FLAGS" is `--preset tuned --coef-init reference --head-scale 1 FLAGS` (TruKAN's
# rows that ran before tuned set its fan-in init). The KANs' tuned rows but `--preset tuned` ran
# before tuned set --tanh-mean: "--no-tanh-mean" marks the unbounded mean (the grid until then).
# SineKAN's rows but `--preset tuned` ran before tuned set its --freq-init low, with the SineKAN
# code's frequencies (`--freq-init reference`).
ROWS = {
    "Brax PPO": (
        [f"results/cpu/brax_ppo-PointMass-s{s}" for s in range(3)],
        [f"{SEEDS}/brax_ppo-s{s}" for s in (3, 4, 5)],
    ),
    "MLP, `--preset brax --widths hidden` (SiLU)": (
        ["results/ablation/brax+our-widths/mlp-PointMass"],
        [f"{SEEDS}/mlp-brax-s3"],
    ),
    "MLP, `--preset tuned --tanh-mean` (SiLU, our widths)": (
        ["results/ablation/tuned+tanh-mean/mlp-PointMass"],
        None,
    ),
    "MLP, `--preset brax --activation tanh` (CleanRL's)": (
        ["results/ablation/brax+cleanrl-tanh/mlp-PointMass"],
        [f"{SEEDS}/mlp-brax+cleanrl-tanh-s3"],
    ),
    "MLP, tanh, `--unroll-length 480 --num-minibatches 32`": (
        [f"{SEEDS}/mlp-brax+batch30720-s0"],
        [f"{SEEDS}/mlp-brax+batch30720-s3"],
    ),
    "MLP, tanh, `--max-std 1.38`": ([f"{SEEDS}/mlp-brax+maxstd1.38-s0"], None),
    "MLP, tanh, `--ent-coef 0.003`": (None, [f"{SEEDS}/mlp-brax+ent0.003-s3"]),
    "MLP, tanh, `--ent-coef 0.001`": (None, [f"{SEEDS}/mlp-brax+ent0.001-s3"]),
    "MLP, `--preset brax --ent-coef 0.002` (= `tuned-ent`)": (
        ["results/ablation/brax-ent/mlp-PointMass"],
        [f"{SEEDS}/mlp-brax+ent0.002-s3"],
    ),
    "TruKAN-Fixed, `--preset tuned`": (
        ["results/cpu-tuned/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned+tanh-mean-s3"],
    ),
    "TruKAN-Fixed, `--preset tuned --no-tanh-mean`": (
        ["results/ablation/tuned-tanh-mean/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned-s3"],
    ),
    "TruKAN-Fixed, `--preset tuned --learning-rate 3e-4`": (
        ["results/ablation/tuned+lr3e-4/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned+lr3e-4-s3"],
    ),
    "TruKAN-Fixed, reference init": (
        ["results/ablation/tuned-reference-init/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned-reference-init-s3"],
    ),
    "TruKAN-Fixed, reference init, `--ent-coef 0.002`": (
        ["results/ablation/tuned-ent/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned-ent-s3"],
    ),
    "TruKAN-Fixed, reference init, `--target-kl 0.05`": (
        ["results/ablation/tuned+kl/trukan-fixed-PointMass"],
        [f"{SEEDS}/trukan-fixed-tuned+kl-s3"],
    ),
    "TruKAN-Learnable, `--preset tuned`": (
        ["results/cpu-tuned/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned+tanh-mean-s3"],
    ),
    "TruKAN-Learnable, `--preset tuned --no-tanh-mean`": (
        ["results/ablation/tuned-tanh-mean/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned-s3"],
    ),
    "TruKAN-Learnable, `--preset tuned --learning-rate 3e-4`": (
        ["results/ablation/tuned+lr3e-4/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned+lr3e-4-s3"],
    ),
    "TruKAN-Learnable, reference init": (
        ["results/ablation/tuned-reference-init/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned-reference-init-s3"],
    ),
    "TruKAN-Learnable, reference init, `--ent-coef 0.002`": (
        ["results/ablation/tuned-ent/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned-ent-s3"],
    ),
    "TruKAN-Learnable, reference init, `--target-kl 0.05`": (
        ["results/ablation/tuned+kl/trukan-learnable-PointMass"],
        [f"{SEEDS}/trukan-learnable-tuned+kl-s3"],
    ),
    "KAN, `--preset tuned`": (
        ["results/cpu-tuned/kan-PointMass"],
        [f"{SEEDS}/kan-tuned+tanh-mean-s3"],
    ),
    "KAN, `--preset tuned --no-tanh-mean`": (
        ["results/ablation/tuned-tanh-mean/kan-PointMass"],
        [f"{SEEDS}/kan-tuned-s3"],
    ),
    "KAN, `--preset tuned --ent-coef 0.002`": (
        ["results/ablation/tuned-ent/kan-PointMass"],
        [f"{SEEDS}/kan-tuned-ent-s3"],
    ),
    "SineKAN, `--preset tuned`": (
        ["results/cpu-tuned/sinekan-PointMass"],
        [f"{SEEDS}/sinekan-tuned+freq-low-s3"],
    ),
    "SineKAN, `--preset tuned --freq-init reference`": (
        ["results/ablation/tuned-freq-low/sinekan-PointMass"],
        [f"{SEEDS}/sinekan-tuned+tanh-mean-s3"],
    ),
    "SineKAN, `--preset tuned --no-tanh-mean`": (
        ["results/ablation/tuned-tanh-mean/sinekan-PointMass"],
        [f"{SEEDS}/sinekan-tuned-s3"],
    ),
    "SineKAN, `--preset tuned --learning-rate 3e-4`": (
        ["results/ablation/tuned+lr3e-4/sinekan-PointMass"],
        None,
    ),
    "SineKAN, `--preset tuned --amplitude-init fan-out`": (
        ["results/ablation/tuned-fan-out/sinekan-PointMass"],
        [f"{SEEDS}/sinekan-tuned-fan-out-s3"],
    ),
}


def last_returns(run_dirs: list[str] | None) -> list[float]:
    """The last eval return of every seed of these runs (finished at the grid's 307,200 steps)."""
    if run_dirs is None:
        return []
    seeds = seed_curves_of([str(ROOT / d) for d in run_dirs])
    assert all(steps[-1] == 307_200 for steps, _ in seeds), run_dirs
    return [float(returns[-1]) for _, returns in seeds]


def cell(returns: list[float]) -> str:
    if not returns:
        return "not run yet"
    return f"{np.mean(returns):.1f} ({min(returns):.1f} - {max(returns):.1f})"


def table() -> str:
    lines = ["| setting | seeds 0-2 | seeds 3-5 | six seeds |", "| --- | --- | --- | --- |"]
    for name, (first, second) in ROWS.items():
        a, b = last_returns(first), last_returns(second)
        both = cell(a + b) if a and b else "not run yet"
        lines.append(f"| {name} | {cell(a)} | {cell(b)} | {both} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
