# Two commands: `make demo` (set up everything, run the main job) and `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.mpreg-installed
OUT    ?= out

.PHONY: demo test lint bench clean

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

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest -q

bench: $(STAMP)
	for b in bench/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(OUT) build *.egg-info
