# Two entry points: `make run` (set up + the main job) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results
# The main job's rolling horizon: H steps, re-solved every M steps (docs/performance.md, Horizon and quality).
# Empty: CoordinatorConfig's defaults (H = 20, M = 1), written once, in the code.
H      ?=
M      ?=
JOBS   ?= 2
# PROGRESS=0: no progress bars (they are drawn only on a terminal anyway; a line per finished run either way)
PROGRESS ?= 1
COORD  := $(if $(H),--horizon $(H)) $(if $(M),--control-period $(M))
NOBARS := $(if $(filter 0,$(PROGRESS)),--no-progress)

.PHONY: setup run experiment suite sumo test test-fast lint bench clean

$(BIN)/.installed: requirements.txt src/*/setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --quiet --upgrade pip
	$(BIN)/pip install --quiet --quiet -r requirements.txt
	$(BIN)/pip install --quiet --quiet --no-deps -e src/mfd_msgs_py -e src/mfd_model -e src/mfd_sim -e src/mfd_coordinator \
		-e src/mfd_bags -e src/mfd_bringup -e src/mfd_foxglove -e src/mfd_experiments
	touch $@

setup: $(BIN)/.installed

run: setup experiment suite

# the case study: 3 scenarios x 4 strategies in closed loop, table + figures in $(OUT)/
experiment: setup
	$(BIN)/mfd-experiment $(COORD) --jobs $(JOBS) $(NOBARS) --out $(OUT)

# the ROS 2 suite over DDS (simulator, coordinator, recorder processes), heavy demand, bag in $(OUT)/suite/
suite: setup
	rm -rf $(OUT)/suite
	$(BIN)/mfd-suite --params-file config/suite.params.yaml $(if $(H),--horizon $(H)) --steps 60 --out $(OUT)/suite

# the SUMO study (docs/sumo.md): the MFD fitted from SUMO past capacity (1 and 3 x heavy spread over every region,
# 4 x heavy with the origins 16 times as loaded, each cut at 90 steps, in parallel), then the default case and the
# congested case rush with every strategy and no control, 5 seeds paired; then the skewed jam (2 x heavy, 60 % to
# region 14) on its fit with B_max = q_c where no capacity was reached, every strategy and no control, run to the end;
# stopped part way, `make sumo` again runs only the runs not saved yet
sumo: setup
	@echo "make sumo: about 8.5 hours on 2 cores (the calibration's 3 runs, 4 x heavy the longest at about half an hour; then 50 SUMO runs of 3-12 min each and 40 of the skewed jam of 4-30 min each, two at a time, measured on a 2-core EPYC); stopped, it resumes"
	$(BIN)/mfd-sumo --network config/manhattan16-sumo.yaml --calibrate 1,3,4:16 --calibration-steps 90 \
		--scenarios heavy,rush --strategies proposed,wdm,nc,sp,none --seeds 5 $(COORD) --jobs $(JOBS) --out $(OUT)/sumo
	$(BIN)/mfd-sumo --network docs/sumo-results/manhattan16-sumo-skewed-qc.yaml --scenarios jam_to14_60 \
		--strategies proposed,wdm,nc,sp,none --seeds 8 --max-run-min 720 $(COORD) --jobs $(JOBS) --out $(OUT)/sumo-skewed

bench: setup
	$(BIN)/mfd-bench --out bench-results

lint: setup
	$(BIN)/ruff check src tests

test: lint
	$(BIN)/python -m pytest -q tests

# the model core and the coordinator without ROS, other processes or long runs (under a minute; two workers:
# these tests share nothing and time nothing)
test-fast: lint
	$(BIN)/python -m pytest -q -n 2 -m "not ros and not process and not slow" tests

clean:
	rm -rf $(VENV) $(OUT) build install log
