# The two commands of the quick start: `make demo` and `make test`. Each makes its own venv.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# pip's own output (stdout and stderr: its notes, setuptools' warnings) goes here, and is shown
# only when a step fails.
PIP_LOG := $(VENV)/pip.log
PIP := $(BIN)/pip install -q --disable-pip-version-check
PIP_FAILED = { echo "make: pip failed; the end of its output ($(PIP_LOG)):" >&2; tail -n 40 $(PIP_LOG) >&2; exit 1; }
ACTIVATE_HINT = make: to have the uwbposed command in this shell: . $(VENV)/bin/activate (or run $(BIN)/uwbposed)

.PHONY: venv demo test lint typecheck pytest model evaluate bench clean

# Everything: the daemon, the train extra (scikit-learn, skl2onnx, matplotlib, ...) and the dev
# tools. A Pi that only runs the daemon needs `pip install .` (see the README).
$(STAMP): pyproject.toml setup.py $(wildcard plugins/*/pyproject.toml)
	@echo "make: setting up $(VENV) (the first time takes a minute or two; pip's own output goes to $(PIP_LOG))"
	@echo "make: [1/4] creating the virtual environment with $(PY)"
	@$(PY) -m venv $(VENV)
	@: > $(PIP_LOG)
	@echo "make: [2/4] upgrading pip"
	@$(PIP) --upgrade pip >>$(PIP_LOG) 2>&1 || $(PIP_FAILED)
	@echo "make: [3/4] installing uwbposed from this checkout (editable) with its train and dev extras"
	@$(PIP) -e '.[dev]' >>$(PIP_LOG) 2>&1 || $(PIP_FAILED)
	@echo "make: [4/4] installing the example plugins (plugins/uwbposed-udpjson, plugins/uwbposed-csvranges)"
	@$(PIP) -e plugins/uwbposed-udpjson -e plugins/uwbposed-csvranges >>$(PIP_LOG) 2>&1 || $(PIP_FAILED)
	@touch $(STAMP)
	@echo "make: $(VENV) is ready ($$($(BIN)/uwbposed --version))"
	@echo "$(ACTIVATE_HINT)"

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/uwbposed demo
	@echo "$(ACTIVATE_HINT); then try the README's next steps"

test: $(STAMP)
	$(BIN)/ruff check uwbposed tests benchmarks plugins
	$(BIN)/mypy
	$(BIN)/pytest -q

# The paper's recordings (docs/data.md): `make model DATA=path/to/UWB-based-posture-recognition`.
DATA ?= ../shared/datasets/uwb-posture

# Rebuild the bundled default model (and its card) from $(DATA).
model: $(STAMP)
	@test -d "$(DATA)" || { echo "make: no recordings at DATA=$(DATA); get them and say where: docs/data.md" >&2; exit 66; }
	$(BIN)/uwbposed train --data $(DATA) --output models/default.onnx --report models/evaluation/results.json --force

evaluate: $(STAMP)
	@test -d "$(DATA)" || { echo "make: no recordings at DATA=$(DATA); get them and say where: docs/data.md" >&2; exit 66; }
	$(BIN)/uwbposed evaluate --data $(DATA) --output models/evaluation --paper-config --force
	$(BIN)/uwbposed evaluate-enrollment --data $(DATA) --output models/evaluation --force

bench: $(STAMP)
	$(BIN)/uwbposed bench

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache
