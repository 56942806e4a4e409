# Two entry points: `make run` (set up + the main job) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results

.PHONY: setup run test bench clean

$(BIN)/.installed: requirements.txt src/*/setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps -e src/mfd_msgs_py -e src/mfd_sim -e src/mfd_coordinator
	touch $@

setup: $(BIN)/.installed

run: setup
	$(BIN)/mfd-plant

test: setup
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf $(VENV) $(OUT) build install log
