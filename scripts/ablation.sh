#!/usr/bin/env bash
# The RPO ablation (docs/tuning.md): one setting changed at a time from the paper's preset
# toward Brax PPO's, from the brax preset back toward the paper's and from tuned toward RPO's
# perturbation, on the CPU grid's tasks and size (64 envs, 307,200 steps, 3 seeds in one
# program, 16 eval episodes).
#
#   bash scripts/ablation.sh [SETTING ...]      (default: every setting below)
#   MODELS="mlp trukan-fixed" TASKS="PointMass CartpoleSwingup WalkerWalk" bash scripts/ablation.sh
#   DRY_RUN=1 bash scripts/ablation.sh SETTING   # print each cell's command, run nothing
#
# Each cell is results/ablation/SETTING/MODEL-TASK (metrics.jsonl, config.json); a finished
# cell is skipped and an unfinished one resumed from its checkpoint. The paper setting itself
# is the committed grid (results/cpu). Table: python analyze.py table results/ablation/*/*
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
MODELS=${MODELS:-"mlp trukan-fixed"}
TASKS=${TASKS:-"PointMass CartpoleSwingup WalkerWalk"}
STEPS=307200
SIZE="--perturb update --num-seeds 3 --num-envs 64 --num-eval-envs 16 --total-steps $STEPS --eval-every 61440"
declare -A FLAGS=(
  [paper+gamma]="--gamma 0.995"
  [paper+steps]="--accumulate 1"
  [paper+ent]="--ent-coef 0.01"
  [paper+zeta0]="--zeta 0"
  [paper+rollout]="--perturb rollout"
  [paper+raw-rewards]="--no-normalize-rewards --reward-scale 10 --no-clip-value"
  [paper+adam]="--clip-eps 0.3 --weight-decay 0 --max-grad-norm 0 --adam-b2 0.999"
  [paper+gamma+steps+ent]="--gamma 0.995 --accumulate 1 --ent-coef 0.01"
  [paper+no-ln]="--norm none"  # TruKAN only (MODELS=trukan-fixed)
  [paper+gamma+steps+ent+no-ln]="--gamma 0.995 --accumulate 1 --ent-coef 0.01 --norm none"
  [paper+no-input-ln]="--norm layernorm-hidden"  # TruKAN only
  [brax]="--preset brax"
  [brax+no-input-ln]="--preset brax --norm layernorm-hidden"  # TruKAN only
  [brax+tanh]="--preset brax --norm tanh"  # TruKAN only
  [brax+cleanrl-tanh]="--preset brax --activation tanh"  # the MLP only: CleanRL's tanh
  [brax+batch]="--preset brax --unroll-length 480 --num-minibatches 32"  # Brax's data per update
  [brax+squash]="--preset brax --squash tanh"  # Brax's tanh-squashed Gaussian and its entropy
  [brax+hidden256]="--preset brax --hidden 256"  # the MLP only: Brax's value width, 2 layers
  [brax+hidden32]="--preset brax --hidden 32"  # the MLP only: Brax's policy width, 2 layers
  [brax+our-widths]="--preset brax --widths hidden"  # the MLP only: 2 layers of --hidden each
  [brax+our-policy-widths]="--preset brax --widths brax-value"  # the MLP only
  [brax+our-value-widths]="--preset brax --widths brax-policy"  # the MLP only
  [brax-gamma]="--preset brax --gamma 0.97"
  [brax-epochs]="--preset brax --update-epochs 4"
  [brax-ent]="--preset brax --ent-coef 0.002"
  [brax-zeta]="--preset brax --zeta 0.1"
  [brax-rewards]="--preset brax --normalize-rewards --reward-scale 1 --clip-value"
  [tuned-tanh-mean]="--preset tuned --no-tanh-mean"  # the KANs: the unbounded mean of tuned until
  [tuned+tanh-mean]="--preset tuned --tanh-mean"  # b9a4ca5; the MLP: tuned with the bounded mean
  [tuned-gamma]="--preset tuned --gamma 0.97"
  [tuned-epochs]="--preset tuned --update-epochs 4"
  [tuned-ent]="--preset tuned --ent-coef 0.002"
  [tuned-ent5e-3]="--preset tuned --ent-coef 0.005"  # halfway (in log) between tuned-ent and tuned
  [tuned-head]="--preset tuned --head-scale 1 --amplitude-init fan-out"  # SineKAN: its code's init
  [tuned-ent-head]="--preset tuned --ent-coef 0.002 --head-scale 1 --amplitude-init fan-out"
  [tuned-fan-out]="--preset tuned --amplitude-init fan-out"  # SineKAN only: the code's amplitudes
  [tuned-ent-fan-out]="--preset tuned --ent-coef 0.002 --amplitude-init fan-out"  # SineKAN only
  [tuned-freq-low]="--preset tuned --freq-init reference"  # SineKAN: the code's frequencies
  [tuned+freq-g]="--preset tuned --freq-init g"  # SineKAN only: frequencies g in every layer
  [tuned+freq-g+lr3e-4]="--preset tuned --freq-init g --learning-rate 3e-4"  # SineKAN only
  [tuned+freq-g+kl]="--preset tuned --freq-init g --target-kl 0.05"  # SineKAN only
  [tuned+freq-g+lr5e-4]="--preset tuned --freq-init g --learning-rate 5e-4"  # SineKAN only
  [tuned+std0.5]="--preset tuned --max-std 0.5"  # the std bound halved: the bonus holds it there
  [tuned+max-std0.5]="--preset tuned --max-std 0.5"  # SineKAN: tuned+std0.5 at the bounded mean
  [tuned-reference-init]="--preset tuned --coef-init reference --head-scale 1"  # TruKAN only
  [tuned+kl]="--preset tuned --target-kl 0.05"  # CleanRL's early stop against the falls
  [tuned+lr3e-4]="--preset tuned --learning-rate 3e-4"  # smaller steps against the falls
  [tuned+lr3e-3]="--preset tuned --learning-rate 3e-3"  # larger steps: SineKAN does worse at 3e-4
  [tuned+squash]="--preset tuned --squash tanh"
  [tuned+grad-clip]="--preset tuned --max-grad-norm 0.5"  # the paper's clip against SineKAN's KL spikes
  [tuned+ln]="--preset tuned --layer-norm"  # SineKAN only: LayerNorm before every layer
  [tuned-rewards]="--preset tuned --normalize-rewards --reward-scale 1 --clip-value"
  [tuned+zeta]="--preset tuned --zeta 0.1"  # RPO's perturbation at the walk task's zeta
  [tuned+zeta+rollout]="--preset tuned --zeta 0.1 --perturb rollout"  # and Algorithm 1's placement
  [tuned+zeta+rollout+floor]="--preset tuned --zeta 0.1 --perturb rollout --min-std 0.1"  # std >= zeta
)
# TruKAN's cells of these settings ran before tuned set TruKAN's --coef-init fan-in --head-scale
# 0.01, so they keep the TruKAN code's init (as tuned-reference-init, the former tuned cells).
REFERENCE_INIT=(tuned-gamma tuned-epochs tuned-ent tuned-rewards tuned+std0.5 tuned+kl tuned+zeta
                tuned+zeta+rollout tuned+zeta+rollout+floor)
# The MLP's cells of these settings ran before brax set Brax PPO's widths (--widths brax), so
# they keep the MLP's two layers of --hidden: compare them with brax+our-widths.
HIDDEN_WIDTHS=(brax+batch brax+cleanrl-tanh brax+hidden256 brax+hidden32 brax+squash brax-ent
               brax-epochs brax-gamma brax-rewards brax-zeta)
# The cells of these settings ran before tuned set --tanh-mean (the MLP's tuned unsets it), so
# they keep the unbounded mean: compare them with tuned-tanh-mean (the tuned grid until then).
UNBOUNDED_MEAN=(tuned-gamma tuned-epochs tuned-ent tuned-ent5e-3 tuned-head tuned-ent-head
                tuned-fan-out tuned-ent-fan-out tuned+std0.5 tuned-reference-init tuned+kl
                tuned+lr3e-4 tuned+lr3e-3 tuned+squash tuned-rewards tuned+zeta tuned+zeta+rollout
                tuned+zeta+rollout+floor)
# SineKAN's cells of these settings ran before tuned set its --freq-init low, so they keep the
# SineKAN code's frequencies: compare them with tuned-freq-low (the tuned grid until then).
REFERENCE_FREQ=(tuned-tanh-mean tuned-ent tuned-head tuned-ent-head tuned-fan-out tuned-ent-fan-out
                tuned+max-std0.5 tuned+kl tuned+lr3e-4 tuned+lr3e-3 tuned+squash tuned+grad-clip
                tuned+ln)
declare -A FILE=([mlp]=rpo_mlp.py [trukan-fixed]=rpo_trukan.py [kan]=rpo_kan.py
                 [sinekan]=rpo_sinekan.py [trukan-learnable]="rpo_trukan.py --learnable-knots")
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
for setting in "${@:-${!FLAGS[@]}}"; do
  [ -n "${FLAGS[$setting]+x}" ] || { echo "error: unknown setting $setting" >&2; exit 2; }
  for task in $TASKS; do for model in $MODELS; do
    dir=results/ablation/$setting/$model-$task flags=${FLAGS[$setting]}
    if [[ $model == trukan-* && " ${REFERENCE_INIT[*]} " == *" $setting "* ]]; then
      flags+=" ${FLAGS[tuned-reference-init]#--preset tuned }"; fi
    if [[ $model == mlp && " ${HIDDEN_WIDTHS[*]} " == *" $setting "* ]]; then
      flags+=" --widths hidden"; fi
    if [[ " ${UNBOUNDED_MEAN[*]} " == *" $setting "* ]]; then flags+=" --no-tanh-mean"; fi
    if [[ $model == sinekan && " ${REFERENCE_FREQ[*]} " == *" $setting "* ]]; then
      flags+=" --freq-init reference"; fi
    if [ -n "${DRY_RUN:-}" ]; then echo "${FILE[$model]} --task $task $SIZE $flags --run-dir $dir"; continue; fi
    if grep -qs "\"env_steps\": $STEPS," "$dir/metrics.jsonl"; then echo "$dir: finished"
    elif [ -f "$dir/checkpoint.npz" ]; then $PY ${FILE[$model]%% *} --resume "$dir"
    else rm -rf "$dir"; $PY ${FILE[$model]} --task "$task" $SIZE $flags --run-dir "$dir"
    fi
  done; done
done
