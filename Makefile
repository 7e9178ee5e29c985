# Two commands on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SCENE ?= data/scenes/experiment_1a.yaml

.PHONY: run test install bench bench-full clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/sloshplan run $(SCENE) -o out/$(notdir $(basename $(SCENE)))

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/sloshplan bench

bench-full: $(STAMP)
	$(BIN)/sloshplan bench --full

clean:
	rm -rf $(VENV) out build *.egg-info
