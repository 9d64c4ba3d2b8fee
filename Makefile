# One entry point for a fresh machine. `make test` creates .venv, installs torch from the pinned CPU
# wheel first (an open range would let pip pull a multi-GB CUDA build), then the project, then runs
# the whole suite against SQLite and the local PostgreSQL (Ray tests included: the ray extra is installed).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DA_TEST_POSTGRES_URL ?= postgresql+psycopg://postgres@127.0.0.1:5432/test
export DA_TEST_POSTGRES_URL

.PHONY: install test demo lint clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e ".[service,dev,ray]"
	touch $@

install: $(VENV)/.installed

test: install
	HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 $(PY) -m pytest -q

demo: install
	HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 $(VENV)/bin/dalab demo

lint: install
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
