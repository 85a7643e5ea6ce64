# The two commands of the quick start: `make demo` and `make test`. Each makes its own venv.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint typecheck pytest model evaluate bench clean

# Everything: the daemon, the train extra (scikit-learn, skl2onnx, matplotlib, ...) and the dev
# tools. A Pi that only runs the daemon needs `pip install .` (see the README).
$(STAMP): pyproject.toml setup.py $(wildcard plugins/*/pyproject.toml)
	@echo "make: setting up $(VENV) (the first time takes a minute or two; pip's own output is hidden)"
	@echo "make: [1/4] creating the virtual environment with $(PY)"
	@$(PY) -m venv $(VENV)
	@echo "make: [2/4] upgrading pip"
	@$(BIN)/pip install -q --upgrade pip
	@echo "make: [3/4] installing uwbposed from this checkout (editable) with its train and dev extras"
	@$(BIN)/pip install -q -e '.[dev]'
	@echo "make: [4/4] installing the example plugins (plugins/uwbposed-udpjson, plugins/uwbposed-csvranges)"
	@$(BIN)/pip install -q -e plugins/uwbposed-udpjson -e plugins/uwbposed-csvranges
	@touch $(STAMP)
	@echo "make: $(VENV) is ready ($$($(BIN)/uwbposed --version))"

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/uwbposed demo

test: $(STAMP)
	$(BIN)/ruff check uwbposed tests benchmarks plugins
	$(BIN)/mypy
	$(BIN)/pytest -q

# The paper's recordings (docs/data.md): `make model DATA=path/to/UWB-based-posture-recognition`.
DATA ?= ../shared/datasets/uwb-posture

# Rebuild the bundled default model (and its card) from $(DATA).
model: $(STAMP)
	@test -d "$(DATA)" || { echo "make: no recordings at DATA=$(DATA); get them and say where: docs/data.md" >&2; exit 66; }
	$(BIN)/uwbposed train --data $(DATA) --output models/default.onnx --report models/evaluation/results.json

evaluate: $(STAMP)
	@test -d "$(DATA)" || { echo "make: no recordings at DATA=$(DATA); get them and say where: docs/data.md" >&2; exit 66; }
	$(BIN)/uwbposed evaluate --data $(DATA) --output models/evaluation --paper-config
	$(BIN)/uwbposed evaluate-enrollment --data $(DATA) --output models/evaluation

bench: $(STAMP)
	$(BIN)/uwbposed bench

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
