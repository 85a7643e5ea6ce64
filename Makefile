# The two commands of the quick start: `make demo` and `make test`. Each makes its own venv.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck pytest model evaluate bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/pip install -q -e plugins/uwbposed-udpjson
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/uwbposed demo

test: $(STAMP)
	$(BIN)/ruff check uwbposed tests benchmarks plugins
	$(BIN)/mypy
	$(BIN)/pytest -q

# Rebuild the bundled default model from ../shared/datasets/uwb-posture.
model: $(STAMP)
	$(BIN)/uwbposed train --data ../shared/datasets/uwb-posture --output models/default.onnx --report models/evaluation/results.json

evaluate: $(STAMP)
	$(BIN)/uwbposed evaluate --data ../shared/datasets/uwb-posture --output models/evaluation --paper-config
	$(BIN)/uwbposed evaluate-enrollment --data ../shared/datasets/uwb-posture --output models/evaluation

bench: $(STAMP)
	$(BIN)/uwbposed bench

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
