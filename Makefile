# MOTPose developer commands. `make test` is the test command CI runs.
VENV := .venv
PY := $(VENV)/bin/python
export PYTHONUNBUFFERED := 1

.PHONY: setup test lint demo bench clean

setup:
	@bash tools/setup.sh

lint: setup
	$(PY) -m ruff check .

test: setup
	$(PY) -m ruff check .
	$(PY) -m pytest -q

# 0.05: the shipped model's score threshold, chosen on its validation sequences (results/threshold_fused_best.json)
demo: setup
	$(VENV)/bin/motpose demo --informed --score-threshold 0.05

bench: setup
	$(VENV)/bin/motpose bench --out benchmarks/bench.json

clean:
	rm -rf build out .pytest_cache .ruff_cache
