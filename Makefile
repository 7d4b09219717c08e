# Two commands do all the set-up on a fresh machine (see README):
#   make serve   creates .venv, installs the tuner, runs the browser tuner on 127.0.0.1:8080
#   make test    the same install plus the test extras and Chromium, then the whole test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: serve test lint browser bench

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

serve: $(STAMP)
	$(BIN)/gait-tuner serve

# Chromium for the real-browser tests (Debian package; never `playwright install`).
browser:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "note: Chromium missing and not root: browser tests will be skipped"; fi; \
	fi

lint: $(STAMP)
	$(BIN)/ruff check tuner tests benchmarks
	$(BIN)/ruff format --check tuner tests benchmarks
	$(BIN)/mypy

test: $(STAMP) browser lint
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; MUJOCO_GL=egl $(BIN)/python $$b || exit 1; done
