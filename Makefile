# The two commands of the README: `make demo` and `make test`. Both build .venv from scratch if needed.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
SCENE  ?= data/demo_room
RUN    ?= runs/demo_room

.PHONY: demo test install install-extras clean results

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# A regular (non-editable) install, as users and CI get it.
install: $(BIN)/python
	$(BIN)/pip install -q '.[test]'

# The optional extras the tests of `run --viewer` and `batch` need (rerun-sdk, ray).
install-extras: install
	$(BIN)/pip install -q '.[test,viewer,batch]'

# Synthesise the default benchmark room, map it with the defaults (on a CPU: 3DGS at half resolution), evaluate, print the table.
demo: install
	$(BIN)/onlinepg-ti synth $(SCENE) --scene room --noise realistic --seed 0
	$(BIN)/onlinepg-ti run $(SCENE) --out $(RUN) --overwrite
	$(BIN)/onlinepg-ti eval $(RUN) --gt $(SCENE) --per-class

# One worker per core, at most 4: each holds a Taichi runtime and up to ~2 GB of memory.
test: install-extras
	$(BIN)/python -m pytest -n auto --maxprocesses 4

# Regenerate docs/RESULTS.md (about 4.5 h on 2 cores; tools/make_results.py lists the sections and their times).
results: install
	$(BIN)/python tools/make_results.py

clean:
	rm -rf $(VENV) build *.egg-info data/demo_room runs/demo_room
