# dtcp-bench: every stage is a `dtcp-bench` sub-command; these targets are the short forms.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION := 2.13.0
PIP_VERSION := 26.3.1
# the tested set of every package (`make lock` refreshes it, `make lock-check` checks it)
LOCK := requirements.lock
# pytest-xdist processes for `make test` (auto: one per core)
TEST_WORKERS ?= auto
# the seed, town, weather and output folder `make render` uses
TOWN ?= town05_mixed
WEATHER ?= HardRainNight
SEED ?= 0
RENDER_OUT ?= runs/render
# `make evaluate`: agent spec, route suite, evaluation seeds, run folder, worker processes
AGENT ?= agents/rule_based.toml
SUITE ?= routes/lav.toml
SEEDS ?= 0-4
WORKERS ?= 2
OUT ?= runs/eval/$(notdir $(basename $(AGENT)))_$(notdir $(basename $(SUITE)))

.PHONY: install lock lock-check test test-fast lint format type bench render clean evaluate expert collect train compare study
# `make compare` / `make study`: the study profile (smoke, quick, paper) and its folder (re-running resumes)
PROFILE ?= quick
STUDY_OUT ?= runs/study/$(PROFILE)
# `make expert`: where the Roach-style expert trains, for how many env steps, with which seed
EXPERT_OUT ?= runs/roach
EXPERT_STEPS ?= 200000
EXPERT_SEED ?= 2021
# `make collect`: expert spec, route suite, episodes, collection seed, dataset root (re-running resumes);
# COLLECT_FLAGS: recovery data (steer offsets, the expert's clean labels) and the camera's class map, which
# the study recipe trains on (empty them for plain demonstrations)
COLLECT_AGENT ?= agents/rule_based_beta.toml
COLLECT_SUITE ?= routes/train.toml
EPISODES ?= 56
COLLECT_SEED ?= 0
COLLECT_FLAGS ?= --perturb '{}' --semantic
DATA ?= data/rule_based_beta_train
# `make train`: student (tcp or dtcp), seed, dataset root, run folder (re-running resumes from its last.pt),
# recipe (study: what the study trains with; tcp: TCP's own), epochs and frames per epoch
MODEL ?= dtcp
TRAIN_SEED ?= 0
TRAIN_DATA ?= data/rule_based_beta_train
TRAIN_OUT ?= runs/train/$(MODEL)_seed$(TRAIN_SEED)
RECIPE ?= study
TRAIN_EPOCHS ?= 13
TRAIN_FLAGS ?= --set samples_per_epoch=40000 --set keep_every_epochs=3

install:  ## create .venv, install torch (CPU build) first, then the project and its dev extras at the locked versions
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install pip==$(PIP_VERSION)
	$(BIN)/pip install -c $(LOCK) torch==$(TORCH_VERSION)
	$(BIN)/pip install -c $(LOCK) -e ".[dev]"

lock:  ## re-resolve the newest versions pyproject.toml admits in a fresh venv and pin them in requirements.lock
	rm -rf .venv-lock
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/pip install pip==$(PIP_VERSION)
	.venv-lock/bin/pip install torch==$(TORCH_VERSION)
	.venv-lock/bin/pip install -e ".[dev]"
	.venv-lock/bin/python tools/lock.py write .venv-lock
	rm -rf .venv-lock
	@echo "now: make install && make test, and commit requirements.lock with what changed"

lock-check:  ## exit 1 unless requirements.lock matches pyproject.toml and the installed packages
	$(BIN)/python tools/lock.py check

test:  ## the whole test suite (slow end-to-end smokes included), one process per core
	SDL_VIDEODRIVER=dummy $(BIN)/pytest -q -n $(TEST_WORKERS)

test-fast:  ## unit tests only, no slow end-to-end runs
	SDL_VIDEODRIVER=dummy $(BIN)/pytest -q -n $(TEST_WORKERS) -m "not slow"

lint:  ## ruff check, ruff format --check, mypy
	$(BIN)/ruff check dtcp_bench tests benchmarks tools
	$(BIN)/ruff format --check dtcp_bench tests benchmarks tools
	$(BIN)/mypy dtcp_bench

format:
	$(BIN)/ruff format dtcp_bench tests benchmarks tools
	$(BIN)/ruff check --fix dtcp_bench tests benchmarks tools

type:
	$(BIN)/mypy dtcp_bench

bench:  ## speed benchmarks: each prints a ratio against a baseline measured in the same run
	SDL_VIDEODRIVER=dummy $(BIN)/python benchmarks/run_all.py

render:  ## camera frame, semantic map and BEV of a town as PNGs
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench render --town $(TOWN) --seed $(SEED) --weather $(WEATHER) --out $(RENDER_OUT)

evaluate:  ## evaluate AGENT on SUITE x SEEDS with WORKERS processes; results in OUT (resumes a matching run)
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench evaluate --agent $(AGENT) --suite $(SUITE) --seeds $(SEEDS) \
		--out $(OUT) --workers $(WORKERS) $(if $(wildcard $(OUT)/manifest.json),--resume,)

expert:  ## train the Roach-style PPO expert (resumes from EXPERT_OUT/checkpoints if present)
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench expert train --out $(EXPERT_OUT) --total-timesteps $(EXPERT_STEPS) \
		--seed $(EXPERT_SEED) $(if $(wildcard $(EXPERT_OUT)/checkpoints/*.zip $(EXPERT_OUT)/bc/state.json),--resume,)

collect:  ## record COLLECT_AGENT's demonstrations on COLLECT_SUITE into DATA (skips finished episodes)
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench collect --agent $(COLLECT_AGENT) --suite $(COLLECT_SUITE) \
		--episodes $(EPISODES) --seed $(COLLECT_SEED) --out $(DATA) --workers $(WORKERS) $(COLLECT_FLAGS)

train:  ## train MODEL (tcp or dtcp) on TRAIN_DATA with TRAIN_SEED into TRAIN_OUT (resumes from its last.pt)
	$(BIN)/dtcp-bench train --model $(MODEL) --data $(TRAIN_DATA) --seed $(TRAIN_SEED) --out $(TRAIN_OUT) \
		--recipe $(RECIPE) --epochs $(TRAIN_EPOCHS) $(TRAIN_FLAGS)

compare:  ## the TCP vs DTCP study, quick profile (54-70 min measured on 2 cores; README): expert -> data -> 5 seeds x 2 -> report
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench study --profile quick --out runs/study/quick --workers $(WORKERS)

study:  ## the study of PROFILE (smoke, quick or paper) into STUDY_OUT
	SDL_VIDEODRIVER=dummy $(BIN)/dtcp-bench study --profile $(PROFILE) --out $(STUDY_OUT) --workers $(WORKERS)

clean:
	rm -rf .pytest_cache .mypy_cache .ruff_cache build dist *.egg-info
