# The commands in the README: `make demo`, `make lesson` and `make test`. Each builds .venv itself.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-dev

.PHONY: demo lesson test test-slow lint bench clean system-deps

# Packages go in with uv (pinned; from PyPI, like pip): it installs and byte-compiles them in
# parallel, about a third faster than pip here from an empty cache.
UV_VERSION := 0.13.15
INSTALL := $(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet uv==$(UV_VERSION)

# icu-sepsis ships the ICU-Sepsis MDP (its dynamics.npz, read by tether.envs.sepsis). It is installed
# without its declared dependencies (the old gym, pandas, scikit-learn, ...): tether reads only
# that file and never imports the package, and old gym would sit beside gymnasium for nothing.
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(INSTALL) -e .
	$(INSTALL) --no-deps icu-sepsis==2.0.1
	touch $@

$(STAMP): $(BIN)/python pyproject.toml
	$(INSTALL) -e '.[dev]'
	$(INSTALL) --no-deps icu-sepsis==2.0.1
	touch $@ $(VENV)/.installed

# tether fit on the clinicians' log of ICU-Sepsis at the standard budget (minutes); --resume reuses
# what an earlier `make demo` trained. Its last three lines: the decision, the estimate, the report.
demo: $(VENV)/.installed
	$(BIN)/tether fit icu-sepsis-v0 --out fit-icu-sepsis --resume

lesson: $(VENV)/.installed
	$(BIN)/tether lesson

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

# Debian packages the tests use (CI starts from a bare machine): PostgreSQL for the SQL import
# test, Chromium for the report's browser test. Installed only where missing; where that cannot
# be done the tests that need them skip and say why.
system-deps:
	@bash .ci/apt-install.sh postgresql chromium

# pytest exits 5 when it collects nothing; that is a failure here, not a pass. Two workers, one
# test file each at a time (a file's module fixtures are built once): this machine has 2 cores.
test: system-deps lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/throughput.py

# tether against d3rlpy (benchmarks/peers.py), d3rlpy in its own venv; not part of `make test`.
# Options through PEERS_ARGS, e.g. make bench-peers PEERS_ARGS="--dataset FILE --env-id HalfCheetah-v5"
.PHONY: bench-peers
PEERS := .venv-peers
PEERS_REQ := benchmarks/peers-requirements.txt
TORCH := $(shell grep '^torch==' $(PEERS_REQ))

$(PEERS)/.installed: $(PEERS_REQ)
	test -x $(PEERS)/bin/python || $(PY) -m venv $(PEERS)
	$(PEERS)/bin/python -m pip install --quiet --upgrade pip
	$(PEERS)/bin/pip install --quiet $(TORCH)
	$(PEERS)/bin/pip install --quiet -r $(PEERS_REQ)
	$(PEERS)/bin/python -c "import torch; v = '$(TORCH)'.split('==')[1]; \
	  assert torch.__version__.split('+')[0] == v and torch.version.cuda is None, torch.__version__; \
	  print('torch', torch.__version__, 'CPU only')"
	touch $@

bench-peers: $(STAMP) $(PEERS)/.installed
	$(BIN)/python benchmarks/peers.py $(PEERS_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
