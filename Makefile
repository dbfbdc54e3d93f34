PY ?= python
PIP ?= $(PY) -m pip

.PHONY: install test test-all lint bench reproduce reproduce-quick clean

# torch first, from the CPU wheel on disk (a plain `torch` requirement would pull a CUDA build)
install:
	@$(PY) -c "import torch" 2>/dev/null || $(PIP) install torch==2.13.0
	$(PIP) install -e '.[dev]'

test:
	$(PY) -m pytest -q

test-all:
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
	e2eqp reproduce --out results

reproduce-quick:
	e2eqp reproduce --quick --out reproduce-quick

clean:
	rm -rf runs reproduce-quick .pytest_cache .ruff_cache build *.egg-info
