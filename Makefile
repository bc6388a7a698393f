# Two commands do all the set-up on a fresh machine: `make run` and `make test`.
# Both create .venv and install the project into it on first use, and again whenever
# pyproject.toml changes (the stamp file is older than it), with every extra: the core
# alone is `pip install .` (linslam solve/synth and the library), the rest `.[sim,baselines]`.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install run test lint format bench clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[sim,baselines,ray,test]'
	@touch $(STAMP)

install: $(STAMP)

## the main job, headless
run: $(STAMP)
	$(BIN)/linslam run

## the whole test suite (what CI runs), on both cores of the 2-core machines it is timed on:
## pytest-xdist workers, each test file in one worker, so a file's module fixtures (a simulated
## run) are computed once. `make test TEST_WORKERS=4` on a bigger machine; 0 runs serially.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

## slow measurements (tens of minutes): ratios against baselines measured in the same run
BENCHMARKS := cli_startup solve_speed stress scale online_stream online_gps outliers distributed \
              sim_speed frontend_speed pipeline_speed ablation_executors carmen carmen_odometry backend_latency \
              frontend_nees distance_bias odometry_startup
bench: $(STAMP)
	@for b in $(BENCHMARKS); do echo "== benchmarks.$$b"; $(BIN)/python -m benchmarks.$$b || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache
