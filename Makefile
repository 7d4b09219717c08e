# Two commands do all the set-up on a fresh machine (see README):
#   make serve   creates .venv, installs the tuner with everything it runs on ([all]), serves it on 127.0.0.1:8080
#   make test    the same plus the test tools ([all,test], versions pinned by constraints.txt) and Chromium,
#                then lint and the whole test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: serve test lint browser bench constraints

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# One stamp per set of extras: `make serve` never installs the test tools.
$(VENV)/.installed-all: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[all]'
	touch $@

$(VENV)/.installed-test: pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/pip install --quiet -c constraints.txt -e '.[all,test]'
	touch $@ $(VENV)/.installed-all

serve: $(VENV)/.installed-all
	$(BIN)/gait-tuner serve

# Chromium for the real-browser tests (Debian package; never `playwright install`).
browser:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "note: Chromium missing and not root: browser tests will be skipped"; fi; \
	fi

lint: $(VENV)/.installed-test
	$(BIN)/ruff check tuner tests benchmarks tools
	$(BIN)/ruff format --check tuner tests benchmarks tools
	$(BIN)/mypy

test: $(VENV)/.installed-test browser lint
	MUJOCO_GL=egl $(BIN)/python -m pytest -q

bench: $(VENV)/.installed-all
	for b in benchmarks/bench_*.py; do echo "== $$b"; MUJOCO_GL=egl $(BIN)/python $$b || exit 1; done

# Re-pin constraints.txt from the current .venv (after raising a bound in pyproject.toml and testing).
constraints: $(VENV)/.installed-test
	{ echo "# Versions CI installs (make test: pip install -c constraints.txt -e '.[all,test]'); re-pin: make constraints"; \
	  $(BIN)/pip freeze --all --exclude-editable --exclude darwin-gait-tuner --exclude pip | sort -f; } > constraints.txt
