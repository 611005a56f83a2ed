# Two commands for a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export ANNY_CACHE_DIR ?= $(HOME)/.cache/anny
export EVERYBODY_CACHE ?= $(HOME)/.cache/everybody

.PHONY: demo test lint venv install clean bench browser

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch is pinned to the local CPU wheel first, so nothing pulls a CUDA build.
$(VENV)/.installed-%: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[$*]"
	$(BIN)/python -m compileall -q src  # bytecode for the editable package: imports ~0.2 s faster per command
	touch $@

venv: $(VENV)/.installed-test

demo: $(VENV)/.installed-photo
	$(BIN)/everybody demo --out demo_out

lint: $(VENV)/.installed-test
	$(BIN)/ruff check src tests benchmarks

# The report test screenshots report.html in a real headless browser (Debian's chromium).
browser:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } ; } || \
	  echo "chromium not installed (needs root + apt-get); set EVERYBODY_SKIP_BROWSER=1 to skip the browser test"

test: $(VENV)/.installed-test browser
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest tests

bench: $(VENV)/.installed-test
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b; done

clean:
	rm -rf $(VENV) demo_out .pytest_cache
