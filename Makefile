# Two commands: `make demo` (set up everything, run the main job) and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.mpreg-installed
OUT    ?= out

.PHONY: demo test test-fast fuzz lint bench clean

# constraints.txt: the versions the shipped demonstrations were recorded with. PYTHONWARNINGS
# hides only setuptools' notice that every editable install of a package-dir layout prints
# ("Editable installation ... meta path finder"); tests/test_build_clean.py fails on any other.
$(STAMP): pyproject.toml constraints.txt
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (apt-get install python3.11 python3.11-venv)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip -c constraints.txt "setuptools>=77.0.3" wheel
	$(BIN)/python -m pip install -q -c constraints.txt torch==2.13.0
	PYTHONWARNINGS="ignore:Editable installation" \
	  $(BIN)/python -m pip install -q -c constraints.txt -e ".[dev,postgres,ray]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mpreg quickstart --out $(OUT)

# `make test`: the whole suite, in TEST_WORKERS pytest-xdist workers (tests/conftest.py: one
# PostgreSQL database per worker, one worker per test module, the Ray and chromium tests on one
# worker each). `make test-fast`: the same without the tests marked `slow` (the inner loop).
# Three workers on two cores: the suite spends much of its time waiting on the subprocesses,
# servers and fsyncs it starts (2026-12-17, this 2-core AMD EPYC, the same load each time:
# 731 s with -n 2, 554 s with -n 3, 564 s with -n 4; queueing the slow groups first instead
# of xdist's largest-group-first order gave 622 s with -n 3, so xdist's order stays).
TEST_WORKERS ?= 3
PYTEST_XDIST = -n $(TEST_WORKERS) --dist loadgroup

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest -q $(PYTEST_XDIST)

test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest -q $(PYTEST_XDIST) -m "not slow"

# `make fuzz`: the property tests on fresh random examples (`make test` draws the same ones
# every run: tests/conftest.py's `gate` profile); FUZZ_SEED=N replays one run's draws.
FUZZ_SEED ?=
fuzz: $(STAMP)
	$(BIN)/pytest -q $(PYTEST_XDIST) -m hypothesis --hypothesis-profile=explore \
	  $(if $(FUZZ_SEED),--hypothesis-seed=$(FUZZ_SEED))

bench: $(STAMP)
	for b in bench/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(OUT) build *.egg-info
