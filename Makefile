# Two commands do everything: `make run` (the main job) and `make test` (the suite).
# Each creates .venv on first use. torch is installed first and pinned to the CPU wheel:
# a plain `pip install torch` pulls a multi-GB CUDA build.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STEPS ?= 20000
RUN_DIR ?= runs/maze__dipper-reparam__0
SERVE_DIR ?= runs/web__maze__dipper-reparam__0

.PHONY: run train test bench clean-venv

$(BIN)/dipper: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[test,bench]"
	touch $(BIN)/dipper

# the main job: trainer + labelling page on http://127.0.0.1:8000/ (Ctrl-C stops; rerun resumes)
run: $(BIN)/dipper
	$(BIN)/dipper serve --run-dir $(SERVE_DIR)

# headless: DIPPER with the in-process scripted teacher, then an evaluation on held-out mazes
train: $(BIN)/dipper
	$(BIN)/dipper train --env maze --teacher scripted --steps $(STEPS) --seed 0 --run-dir $(RUN_DIR)
	$(BIN)/dipper eval --run-dir $(RUN_DIR) --episodes 20 --seed 0

test: $(BIN)/dipper
	$(BIN)/python -m pytest -q

bench: $(BIN)/dipper
	$(BIN)/python benchmarks/sac_update.py
	$(BIN)/python benchmarks/memory.py
	$(BIN)/python benchmarks/clips.py
	$(BIN)/python benchmarks/api.py
	$(BIN)/python benchmarks/viewer.py
	$(BIN)/python benchmarks/maze.py

clean-venv:
	rm -rf $(VENV)
