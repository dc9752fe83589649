# The two commands a newcomer runs: `make run` and `make test`. Each creates .venv on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PROFILE ?= mission_profiles/climb_up_15deg.toml
OUT ?= out/run

.PHONY: run simulate test bench

# First use only: say what the minute or two of set-up is waiting for, instead of sitting silent.
$(STAMP): pyproject.toml
	@echo "craterhaul set-up (first run only): [1/3] creating $(VENV) with $(PYTHON)"
	@test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	@echo "craterhaul set-up: [2/3] upgrading pip"
	@$(VENV)/bin/python -m pip install --quiet --upgrade pip
	@echo "craterhaul set-up: [3/3] installing craterhaul and its dependencies (numpy, scipy, casadi, eclipse-zenoh,"
	@echo "    pymavlink, ompl, pymoo, mcap, matplotlib, ...): about 1-2 minutes on a fresh machine"
	@$(VENV)/bin/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)
	@echo "craterhaul set-up: done"

run: $(STAMP)
	$(VENV)/bin/craterhaul sil $(PROFILE) --out $(OUT)

simulate: $(STAMP)
	$(VENV)/bin/craterhaul simulate $(PROFILE) --out out/simulate

# The suite starts a few hundred Python processes (SIL runs): with bytecode caching on (PYTHONDONTWRITEBYTECODE
# unset) each loads the project's compiled modules instead of compiling them again (0.3 CPU-s a process).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	env -u PYTHONDONTWRITEBYTECODE $(VENV)/bin/python -m pytest -q

bench: $(STAMP)
	for f in bench/bench_*.py; do $(VENV)/bin/python $$f || exit 1; done
