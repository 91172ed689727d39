# Dual-AEB: `make setup` (idempotent), `make run`, `make test`, `make bench`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# The CPU wheel on the reference machine; a GPU user installs their own torch into the venv
# first (see README) and setup keeps it.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: setup run test bench lint schemas

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e '.[mllm,sim,dev]' --config-settings editable_mode=compat
	touch $(STAMP)

run: setup
	$(BIN)/dual-aeb up

test: setup
	$(BIN)/python -m proto.export --check
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python -m bench.rule_latency
	$(BIN)/python -m bench.mllm_latency
	$(BIN)/python -m bench.gateway_latency

lint: setup
	$(BIN)/ruff check .

schemas: setup
	$(BIN)/python -m proto.export
