# swarmsight — `make demo` sets up a fresh machine and runs the main job; `make test` runs the tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint layers typecheck bench-quick clean

#: the five runtime packages (layers and types are checked over all of them)
PACKAGES := agent ground protocol sim_bridge deploy

# The estimator and the vision engine's warm-up (every kernel a vision job reaches, for a
# downward and a forward camera) compile and cache the numba kernels, so agents start fast.
define WARMUP
import numpy as np
from agent.vision.relpose import estimate_relative_pose
from bench.synthetic import make_problem
p = make_problem(np.random.default_rng(0), 100, outlier_ratio=0.2, noise_px=0.5)
print("estimator ok:", estimate_relative_pose(p.x1, p.x2, p.K1, p.K2).ok)
from agent.vision import upright_kernels as uk
e3, r5 = np.eye(3), np.ones((5, 3))
uk.upright_residuals(np.zeros((2, 5)), e3, e3, e3, r5, r5, 1.0, 1.0, 0.0, 1.0)
uk.upright_lm(np.zeros(5), e3, e3, e3, r5, r5, 1.0, np.ones(1), 1.0, 0.0, 1.0, 1)
from agent.vision.match import match_l2
print("matcher ok:", match_l2(p.x1.astype(np.float32), p.x1.astype(np.float32)).n > 0)
from agent.vision_engine import start_engine
from agent.vision_jobs import EngineConfig
k = (160.0, 0.0, 160.0, 0.0, 160.0, 120.0, 0.0, 0.0, 1.0)
print("vision engine warm-up s:", round(start_engine(EngineConfig(1, k, 90.0, 20.0))[1], 1))
endef
export WARMUP

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,bench]'
	@echo "warming the numba cache of the estimator (compiled once per checkout)..."
	$(BIN)/python -c "$$WARMUP"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/swarmsight demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy $(PACKAGES)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

layers: $(STAMP)
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy $(PACKAGES)

#: the benchmark scripts with a --quick mode (bench/ also holds their library modules)
BENCHES := relpose formation sim featurelink wire missions

bench-quick: $(STAMP)
	mkdir -p out
	for b in $(BENCHES); do $(BIN)/python bench/$$b.py --quick --json out/$$b.json || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache .mypy_cache
