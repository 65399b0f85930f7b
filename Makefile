# E-MASS Bench. Two set-up commands on a fresh machine: `make demo` and `make test`.
# Everything they need is installed from here: Debian packages (as root) and a Python virtualenv.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
BUILD := build
JOBS ?= 2

APT_PACKAGES := gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev \
                clang libclang-rt-14-dev libgtest-dev cmake g++ make socat avrdude python3-venv

.PHONY: all help deps apt venv demo test test-py test-cpp test-slow test-sitl lint firmware emulator cpp \
        fuzz fuzz-short bench clean wheel-check venv-test test-deps figures

all: test

help:
	@echo "make demo      install what is needed, run the four malfunction scenarios on the simulated backend"
	@echo "make test      install what is needed, run every test (pytest, C++ tests, firmware build + size budget)"
	@echo "make bench     run every benchmark; figures in build/bench/*.json (or make bench-NAME)"
	@echo "make fuzz      long libFuzzer run of the C++ frame decoder"
	@echo "make test-slow long soak / full emulator runs"
	@echo "make test-sitl PX4 SITL (SIH) in the loop of emass mavlink (builds PX4 once into build/px4)"
	@echo "make firmware  build firmware_arduino/build/emass_fw.{elf,hex}"

# ---------------------------------------------------------------- dependencies
APT_STAMP := $(BUILD)/.apt-stamp
$(APT_STAMP):
	@mkdir -p $(BUILD)
	@missing=$$(for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages: $$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "error: missing Debian packages: $$missing"; \
	    echo "       run as root: apt-get install -y $$missing"; exit 1; \
	  fi; \
	fi
	@touch $@
apt: $(APT_STAMP)

# The product's dependencies (make demo), then the test extras on top (make test: MAVProxy, MAVSDK, RotorPy, ...)
VENV_STAMP := $(VENV)/.stamp-product
TEST_STAMP := $(VENV)/.stamp-test
$(VENV_STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PIP) install -q --upgrade pip >/dev/null
	$(PIP) install -q -e .
	@touch $@
$(TEST_STAMP): $(VENV_STAMP)
	$(PIP) install -q -e '.[test]'
	@touch $@
venv: $(VENV_STAMP)
venv-test: $(TEST_STAMP)

deps: apt venv
test-deps: apt venv-test

# ---------------------------------------------------------------- builds
CPP_BUILD := $(BUILD)/host
cpp: apt
	@cmake -S . -B $(CPP_BUILD) -DCMAKE_BUILD_TYPE=RelWithDebInfo >/dev/null
	@cmake --build $(CPP_BUILD) -j $(JOBS)

firmware: apt
	@if [ -f firmware_arduino/Makefile ]; then $(MAKE) -s -C firmware_arduino all size-check; \
	 else echo "firmware: not yet present"; fi

emulator: apt firmware
	@if [ -f firmware_arduino/emulator/Makefile ]; then $(MAKE) -s -C firmware_arduino/emulator; fi

# ---------------------------------------------------------------- tests
# Every step runs even if an earlier one failed, so one run shows every failure; the exit status is
# non-zero if any failed.
test: test-deps cpp firmware emulator
	@fail=""; \
	echo "== C++ tests (ctest)"; (cd $(CPP_BUILD) && ctest --output-on-failure -j $(JOBS)) || fail="$$fail ctest"; \
	$(MAKE) -s fuzz-short || fail="$$fail fuzz"; \
	echo "== pytest"; $(VENV)/bin/pytest -q -m "not slow" -p no:cacheprovider || fail="$$fail pytest"; \
	echo "== ruff"; $(VENV)/bin/ruff check . || fail="$$fail ruff"; \
	tests/tools/wheel_check.sh || fail="$$fail wheel"; \
	if [ -n "$$fail" ]; then echo "FAILED:$$fail"; exit 1; fi; echo "make test: all passed"

test-slow: test-deps cpp firmware emulator
	$(VENV)/bin/pytest -q -m slow -p no:cacheprovider

# A real autopilot in the loop (not part of make test): PX4 SITL in SIH mode, built once (cached) by
# tests/mavlink/sitl/build_px4.sh, against emass mavlink --follow-autopilot and the simulated coil driver.
test-sitl: venv-test
	tests/mavlink/sitl/build_px4.sh
	$(VENV)/bin/pytest -v -s -p no:cacheprovider tests/mavlink/sitl_px4.py

lint: venv-test
	$(VENV)/bin/ruff check .

# A wheel of the repository in a fresh virtualenv outside it runs sim:// and the reproduction (part of make test).
wheel-check: venv
	@tests/tools/wheel_check.sh

FUZZ_BIN := $(BUILD)/fuzz/fuzz_frame_decoder
$(FUZZ_BIN): apt $(wildcard protocol/cpp/*.cpp protocol/cpp/*.h tests/protocol/fuzz/*.cpp)
	@if [ -f tests/protocol/fuzz/fuzz_frame_decoder.cpp ]; then mkdir -p $(BUILD)/fuzz; \
	  clang++ -std=c++17 -O1 -g -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
	    -Iprotocol/cpp protocol/cpp/*.cpp tests/protocol/fuzz/fuzz_frame_decoder.cpp -o $@; fi

# The short run's output is filtered by tests/tools/run_fuzz.sh, which keeps the fuzzer's exit status: a
# crash fails make test (tests/test_makefile_gates.py checks it with a crashing target).
FUZZ_CORPUS := $(BUILD)/fuzz/corpus protocol/vectors/corpus
FUZZ_SHORT_SECONDS ?= 60
fuzz-short: $(FUZZ_BIN)
	@echo "== libFuzzer ($(FUZZ_SHORT_SECONDS) s)"
	@tests/tools/run_fuzz.sh $(FUZZ_BIN) $(FUZZ_SHORT_SECONDS) $(FUZZ_CORPUS)

fuzz: $(FUZZ_BIN)
	mkdir -p $(BUILD)/fuzz/corpus
	$(FUZZ_BIN) -max_total_time=$${FUZZ_SECONDS:-1800} -max_len=512 -artifact_prefix=$(BUILD)/fuzz/ $(FUZZ_CORPUS)

# ---------------------------------------------------------------- demo
# The main job on the simulated backend: the paper's four malfunctions through the protocol (table), then
# the same as a logged, catalogued test plan through the bench session, then the offline comparison of
# those logged runs with the simulation, then a small sweep on Dask and its report.
DEMO_DIR := $(BUILD)/demo
DEMO_PORT := sim://?clock=virtual&seed=1
demo: deps firmware
	@$(PY) -m emass.sim_backend.demo
	@rm -rf $(DEMO_DIR); mkdir -p $(DEMO_DIR)
	@echo; echo "== test plan through the bench session (logged to $(DEMO_DIR))"
	@$(VENV)/bin/emass plan tests/data/plans/four_scenarios.toml --port '$(DEMO_PORT)' --data-dir $(DEMO_DIR) \
	  --note "make demo" --json > $(DEMO_DIR)/plan.json || { cat $(DEMO_DIR)/plan.json; exit 1; }
	@$(VENV)/bin/emass runs list --data-dir $(DEMO_DIR)
	@echo; echo "== offline comparison of the logged runs with the simulation"
	@$(VENV)/bin/emass analyze --data-dir $(DEMO_DIR) --out $(DEMO_DIR)/analysis \
	  $$($(PY) -c 'import json; print(" ".join(r["run_id"] for r in json.load(open("$(DEMO_DIR)/plan.json"))["runs"]))')
	@echo; echo "== a small sweep on Dask (physics batch, 2 workers) and its report"
	@$(VENV)/bin/emass sweep tests/data/sweeps/demo.toml --out $(DEMO_DIR)/sweep --workers 2 --no-progress
	@$(VENV)/bin/emass sweep report $(DEMO_DIR)/sweep
	@$(VENV)/bin/emass design $(DEMO_DIR)/sweep --total-mass 2.6 --arm-m 0.25 --shift-mm 5 --time-s 0.5 --top 3 \
	  --worst-over mechanics.friction_coefficient || true
	@echo; echo "demo done: logs, catalogue and rerun files in $(DEMO_DIR); report in $(DEMO_DIR)/analysis/report.html;" \
	  "sweep report in $(DEMO_DIR)/sweep/report.html"

# ---------------------------------------------------------------- benchmarks
BENCHES := $(patsubst tests/benchmarks/bench_%.py,%,$(wildcard tests/benchmarks/bench_*.py))
# Every benchmark runs even if an earlier one missed a target or failed; the exit status is non-zero if any
# did (each prints its targets as met / NOT met). bench-NAME runs one.
bench: test-deps cpp firmware emulator
	@mkdir -p $(BUILD)/bench; fail=""; \
	for b in $(BENCHES); do \
	  echo "== bench-$$b"; $(PY) tests/benchmarks/bench_$$b.py --out $(BUILD)/bench/$$b.json || fail="$$fail bench-$$b"; \
	done; \
	echo "figures in $(BUILD)/bench/"; \
	if [ -n "$$fail" ]; then echo "FAILED (a target missed or not measured):$$fail"; exit 1; fi

# Every benchmark, then their JSONs kept in docs/figures/ and the README's figure table written from them
# (make test checks the table against the kept JSONs).
figures: test-deps cpp firmware emulator
	-@$(MAKE) -s bench
	@mkdir -p docs/figures && cp $(BUILD)/bench/*.json docs/figures/
	@$(PY) tests/benchmarks/figure_table.py --write
	@echo "README.md figure table written from docs/figures/*.json"

bench-%: test-deps cpp firmware emulator
	@mkdir -p $(BUILD)/bench
	$(PY) tests/benchmarks/bench_$*.py --out $(BUILD)/bench/$*.json

clean:
	rm -rf $(BUILD) firmware_arduino/build
