# Every target creates .venv and installs sssjax itself, so each README command works alone on a
# fresh clone: the demos need sssjax's own dependencies (RUN_STAMP), the tests, lint and
# benchmarks its dev extras too (STAMP; installing them on a fresh clone took 53 s against 35 s).
# pip compiles the installed modules one by one; compileall compiles them on every core.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN_STAMP := $(VENV)/.installed-run

.PHONY: demo demo-smoke test test-fast lint bench clean install

install: $(STAMP)

# Creates .venv where missing and installs sssjax with the extras $(1) ("" or "[dev]").
define install_sssjax
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -e '.$(1)'
	$(BIN)/python -m compileall -q -j 0 $(VENV)/lib > /dev/null || true  # as in pip's own compile, a file that does not compile is left
	$(BIN)/python -m sssjax.kernels || echo "sssjax: native CPU kernels not built; XLA's convolutions and solves will be used"
endef

$(STAMP): pyproject.toml
	$(call install_sssjax,[dev])
	touch $(RUN_STAMP) $(STAMP)

# The dev install holds the runtime one: after `make test`, `make demo` installs nothing.
$(RUN_STAMP): pyproject.toml
	$(call install_sssjax,)
	touch $(RUN_STAMP)

demo: $(RUN_STAMP)
	$(BIN)/sssjax demo --out runs/demo

demo-smoke: $(RUN_STAMP)
	$(BIN)/sssjax demo --smoke --out runs/demo-smoke

# Two worker processes (pytest-xdist): most of the suite's time is XLA compiles, which run on
# one core each. A test file stays on one worker, so its module fixtures are built once;
# PYTEST_WORKERS=0 runs everything in this process.
PYTEST_WORKERS ?= 2
PYTEST := $(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile --durations=15

test: $(STAMP)
	$(PYTEST) tests

lint: $(STAMP)
	$(BIN)/ruff check sssjax hw experiments tests
	$(BIN)/ruff format --check sssjax hw experiments tests

test-fast: $(STAMP)
	$(PYTEST) -m "not slow" tests

bench: $(STAMP)
	for f in experiments/benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf runs sessions datasets .pytest_cache
