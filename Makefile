# TruKAN-RPO. `make test` installs everything into .venv and runs the suite (CPU is fine).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
NOW := $(shell date +%Y%m%d-%H%M%S)

.PHONY: install test run plot bench clean

install: $(STAMP)

$(STAMP): requirements.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -r requirements.txt
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest -q --durations=10 tests

# CPU-sized TruKAN-RPO on HumanoidStand (about 10 minutes on 2 cores). On a GPU run
# `python rpo_trukan.py --task stand` for the paper's 4096 envs x 32M steps.
run: install
	$(BIN)/python rpo_trukan.py --task stand --num-envs 64 --num-eval-envs 8 \
	  --total-steps 262144 --eval-every 65536 --run-dir runs/make-run-$(NOW)

# Figure-2-style plot of every run under runs/ (override RUNS=... OUT=...).
RUNS ?= $(wildcard runs/*)
OUT ?= fig.png
plot: install
	$(BIN)/python common.py plot $(RUNS) -o $(OUT)

clean:
	rm -rf $(VENV) .pytest_cache
