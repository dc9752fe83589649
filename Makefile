# The two commands a newcomer runs: `make run` and `make test`. Each creates .venv on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PROFILE ?= mission_profiles/climb_up_15deg.toml
OUT ?= out/run

.PHONY: run simulate test bench

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/craterhaul sil $(PROFILE) --out $(OUT)

simulate: $(STAMP)
	$(VENV)/bin/craterhaul simulate $(PROFILE) --out out/simulate

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -q

bench: $(STAMP)
	for f in bench/bench_*.py; do $(VENV)/bin/python $$f || exit 1; done
