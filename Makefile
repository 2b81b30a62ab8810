# TruKAN-RPO. `make test` installs everything into .venv and runs the suite (CPU is fine).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
NOW := $(shell date +%Y%m%d-%H%M%S)

.PHONY: install lint test tables run render-libs plot bench reproduce reproduce-cpu clean

install: $(STAMP)

# --no-compile: what the suite imports is byte-compiled on first import; pip would compile
# every installed file (measured beside two training runs: 1m36s-1m46s -> 54s).
$(STAMP): requirements.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q --no-compile -r requirements.txt
	touch $(STAMP)

# ruff: the formatter's layout and the linter's rules (pyproject.toml).
lint: install
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

# Three pytest-xdist workers on two cores, each test file one unit (tests/conftest.py says why).
test: install render-libs
	$(BIN)/python -m pytest -q -n 3 --dist loadgroup --no-loadscope-reorder --durations=15 tests

# TruKAN-RPO at the paper's walk settings on FingerSpin, CPU-sized (under 10 minutes on 2
# cores, README), then a video of the first 500 steps of one evaluation episode; the run
# directory also holds learning_curve.png and edges.png. --perturb update: the paper's rollout-side perturbation
# collapses on this task after ~1M steps (docs/deviations.md). TASK=stand
# (walk, run) trains the humanoid instead, at 64 envs and the paper's own perturbation (it
# barely moves in ten CPU minutes); on a GPU run `python rpo_trukan.py --task stand`.
TASK ?= FingerSpin
RUN_DIR ?= runs/make-run-$(NOW)
ifneq ($(filter stand walk run,$(TASK)),)
RUN_SIZE := --num-envs 64 --num-eval-envs 8 --total-steps 262144 --eval-every 65536
else
RUN_SIZE := --perturb update --num-envs 256 --num-eval-envs 16 --total-steps 786432 \
  --eval-every 262144
endif
run: install render-libs
	$(BIN)/python rpo_trukan.py --task $(TASK) $(RUN_SIZE) --run-dir $(RUN_DIR)
	$(BIN)/python analyze.py video $(RUN_DIR) -o $(RUN_DIR)/episode.mp4 --steps 500

# MuJoCo's offscreen renderer (analyze.py video) needs an EGL: Mesa's (software) on a CPU
# machine, the NVIDIA driver's on a GPU one. Installed from Debian's packages where missing.
render-libs:
	@ldconfig -p | grep -q 'libEGL_mesa\|libEGL_nvidia' || \
	  { apt-get update -q && apt-get install -y -q libegl1 libegl-mesa0 libgl1-mesa-dri; }

# Every table in the README and docs/ rebuilt from the committed results/ (analyze.py docs).
tables: install
	$(BIN)/python analyze.py docs README.md docs/*.md

# Figure-2-style plot of every run under runs/ (override RUNS=... OUT=...).
RUNS ?= $(wildcard runs/*)
OUT ?= fig.png
plot: install
	$(BIN)/python analyze.py plot $(RUNS) -o $(OUT)

bench: install
	$(BIN)/python bench.py --trainers --brax --out bench.json

# The paper's grid (and the MLP control) in results/humanoid-paper/, 5 seeds per program;
# rerunning resumes unfinished runs from their checkpoints. Then Playground's Brax PPO on
# HumanoidWalk at 29.5M steps, the most whole eval intervals of its own within the paper's
# 32M (one sitting: it cannot resume).
GRID = "trukan-fixed rpo_trukan.py" "trukan-learnable rpo_trukan.py --learnable-knots" \
       "kan rpo_kan.py" "sinekan rpo_sinekan.py" "mlp rpo_mlp.py"
HUMANOID_RESULTS ?= results/humanoid-paper
BRAX_STEPS := 29491200
# eight evaluations in one program: on an H100, 1.3 s each instead of 9.0 s (docs/performance.md)
EVAL_BATCH := --eval-batch 8
reproduce: install
	for task in walk stand run; do for model in $(GRID); do \
	  set -- $$model; dir=$(HUMANOID_RESULTS)/$$1-$$task; shift; \
	  if [ -f $$dir/checkpoint.npz ]; then $(BIN)/python $$1 --resume $$dir $(EVAL_BATCH) || exit 1; \
	  else $(BIN)/python "$$@" --task $$task --num-seeds 5 $(EVAL_BATCH) --run-dir $$dir || exit 1; fi; \
	done; done
	dir=$(HUMANOID_RESULTS)/brax_ppo-walk; grep -qs '"env_steps": $(BRAX_STEPS),' $$dir/metrics.jsonl || \
	  { rm -rf $$dir; $(BIN)/python brax_ppo.py --task walk --total-steps $(BRAX_STEPS) \
	    --run-dir $$dir; }
	$(BIN)/python analyze.py plot $(HUMANOID_RESULTS)/* -o docs/figure2.png
	$(BIN)/python analyze.py table --paper-grid $(HUMANOID_RESULTS)/*

# The CPU grid (docs/results.md): the five models and Brax PPO on three small DM
# Control tasks, 3 seeds each (one vmapped program per model and task; Brax PPO one program
# per seed), all at one env count and step budget. PRESET=paper (the paper's walk settings,
# --perturb update for every model) writes results/cpu-paper, PRESET=tuned results/cpu-tuned;
# every preset shares Brax PPO's cells in results/brax-ppo (same size).
# CPU_MODELS='"mlp rpo_mlp.py"' runs one model. Rerunning skips finished cells and
# resumes unfinished RPO ones from their checkpoints; an unfinished Brax PPO cell restarts
# (Brax cannot resume). Compiled programs are cached in .jax_cache, which shortens Brax PPO's
# later seeds. CPU_STEPS must be a whole number of CPU_EVAL and of Brax PPO's eval interval
# (307,200 steps at 64 envs). CPU_JOBS=2 trains two cells side by side (one program keeps
# only ~1.4 of 2 cores busy); a failed cell fails the grid once the others have finished.
PRESET ?= paper
CPU_RESULTS ?= results/cpu-$(PRESET)
BRAX_RESULTS ?= results/brax-ppo
CPU_TASKS ?= WalkerWalk CartpoleSwingup PointMass
CPU_ENVS ?= 64
CPU_STEPS ?= 307200
CPU_EVAL ?= 61440
CPU_FIGURE ?= $(if $(filter paper,$(PRESET)),docs/cpu_grid.png,docs/cpu_grid_$(PRESET).png)
CPU_RPO = --preset $(PRESET) --perturb update --num-seeds 3 --num-envs $(CPU_ENVS) --num-eval-envs 16 \
  --total-steps $(CPU_STEPS) --eval-every $(CPU_EVAL)
CPU_MODELS = "trukan-fixed rpo_trukan.py" "trukan-learnable rpo_trukan.py --learnable-knots" \
       "kan rpo_kan.py" "sinekan rpo_sinekan.py" "mlp rpo_mlp.py"
CPU_DONE = grep -qs '"env_steps": $(CPU_STEPS),' $$dir/metrics.jsonl
# Each line a cell prints starts with the cell's name.
CPU_LOG = 2>&1 | sed -u 's|^|$$name: |'
CPU_JOBS ?= 1
reproduce-cpu: install
	export JAX_COMPILATION_CACHE_DIR=$(CURDIR)/.jax_cache PYTHONUNBUFFERED=1; \
	for task in $(CPU_TASKS); do for seed in 0 1 2; do name=brax_ppo-$$task-s$$seed; dir=$(BRAX_RESULTS)/$$name; \
	  if $(CPU_DONE); then echo "$$dir: finished" >&2; else echo "{ rm -rf $$dir; \
	  $(BIN)/python brax_ppo.py --task $$task --seed $$seed --num-envs $(CPU_ENVS) --num-eval-envs 16 \
	    --total-steps $(CPU_STEPS) --eval-every $(CPU_STEPS) --run-dir $$dir; } $(CPU_LOG)"; fi; \
	done; for model in $(CPU_MODELS); do \
	  set -- $$model; name=$$1-$$task; dir=$(CPU_RESULTS)/$$name; shift; \
	  if $(CPU_DONE); then echo "$$dir: finished" >&2; \
	  elif [ -f $$dir/checkpoint.npz ]; then echo "$(BIN)/python $$1 --resume $$dir $(CPU_LOG)"; \
	  else echo "{ rm -rf $$dir; $(BIN)/python $$* --task $$task $(CPU_RPO) --run-dir $$dir; } $(CPU_LOG)"; fi; \
	done; done | xargs -r -d '\n' -P $(CPU_JOBS) -I CELL bash -o pipefail -c CELL || exit 1
	cells=$$(ls -d $(CPU_RESULTS)/* $(BRAX_RESULTS)/brax_ppo-* | sort -u); \
	$(BIN)/python analyze.py plot $$cells -o $(CPU_FIGURE) && $(BIN)/python analyze.py table $$cells

clean:
	rm -rf $(VENV) .pytest_cache
