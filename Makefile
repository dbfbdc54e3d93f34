# The project's virtual environment when there is one (the README's first block creates .venv), so
# every target works from a fresh shell; else python3. Override with `make PY=...`.
PY ?= $(if $(wildcard .venv/bin/python),.venv/bin/python,python3)
PIP ?= $(PY) -m pip
# Where torch comes from when it is missing. Empty: pip's own configuration (here, the CPU wheel on
# disk). Elsewhere, a plain `torch` pulls a CUDA build: make install TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=
TORCH ?= torch==2.13.0
# Test-only modules (the `dev` extra): their presence decides whether `make test` installs it first.
DEV_MODULES = pytest hypothesis gymnasium cvxpylayers sympy ray ruff

.PHONY: install dev test test-all lint bench reproduce reproduce-quick clean

# what `e2eqp` needs to run (torch first, so that pip does not pick a CUDA build by itself)
install:
	@$(PY) -c "import torch" 2>/dev/null || $(PIP) install $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) $(TORCH)
	$(PIP) install -e .

# install + the tests' extras
dev: install
	$(PIP) install -e '.[dev]'

test:
	@$(PY) -c "import e2eqp_cli, $(shell echo $(DEV_MODULES) | tr ' ' ',')" 2>/dev/null || $(MAKE) dev PY=$(PY)
	$(PY) -m pytest -q

test-all:
	@$(PY) -c "import e2eqp_cli, $(shell echo $(DEV_MODULES) | tr ' ' ',')" 2>/dev/null || $(MAKE) dev PY=$(PY)
	$(PY) -m pytest -q -m "slow or not slow"

lint:
	$(PY) -m ruff check e2eqp_cli tests bench

bench:
	$(PIP) install -e '.[bench]'
	$(PIP) install --no-deps qpth
	$(PY) bench/qp.py
	$(PY) bench/policies.py
	$(PY) bench/train_step.py
	$(PY) bench/ill_conditioned.py

reproduce:
	$(PY) -m e2eqp_cli reproduce --out results

reproduce-quick:
	$(PY) -m e2eqp_cli reproduce --quick --out reproduce-quick

clean:
	rm -rf runs reproduce-quick .pytest_cache .ruff_cache build *.egg-info
