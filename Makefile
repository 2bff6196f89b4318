# hilo — one command to set up and run (`make demo`), one to set up and test (`make test`).
# Everything is installed from the package registries into .venv and target/; re-running is fast
# when nothing changed (stamp files track the pinned requirement lists).

SHELL := /bin/bash
PY_BOOT ?= python3
VENV := .venv
PY := $(VENV)/bin/python3
export PYO3_PYTHON := $(abspath $(PY))
export SUMO_HOME := $(abspath $(VENV))/lib/python3.11/site-packages/sumo
export ORT_DYLIB_PATH := $(abspath $(VENV))/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1
CARGO ?= cargo
BIN := target/release
SCENARIO := build/scenarios/grid/grid.sumocfg
STEPS ?= 3000
MODELS := build/models

.PHONY: demo test build scenario models lint unit integration pytest clean help

help:
	@echo "make demo   set up everything, then run the default scenario ($(STEPS) steps) through hilod"
	@echo "make test   set up everything, then run every test (lint, unit, integration, Python)"

$(VENV)/.runtime: requirements/runtime.txt
	test -x $(PY) || $(PY_BOOT) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements/runtime.txt
	touch $@

$(VENV)/.train: requirements/train.txt requirements/runtime.txt $(VENV)/.runtime
	$(PY) -m pip install --disable-pip-version-check -q -r requirements/train.txt
	touch $@

build: $(VENV)/.runtime
	$(CARGO) build --release --workspace --bins

$(SCENARIO): scripts/make_scenario.py $(VENV)/.runtime
	$(PY) scripts/make_scenario.py --out $(dir $(SCENARIO))

scenario: $(SCENARIO)

demo: build $(SCENARIO)
	$(BIN)/hilo-sumo run --scenario $(SCENARIO) --steps $(STEPS) --out out/demo

# Models exported for the tests: an untrained command-conditioned Wayformer (training is issue 3)
# and one with a deliberately wrong schema, which hilod must refuse.
$(MODELS)/wayformer-untrained.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant command --seed 0 --out ../$@

$(MODELS)/bad-schema.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant bad-schema --out ../$@

models: $(MODELS)/wayformer-untrained.onnx $(MODELS)/bad-schema.onnx

lint: $(VENV)/.runtime
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings

# Unit and integration tests (real hilod, real hilo-sumo, real SUMO, real shared memory).
integration: build $(SCENARIO) models
	rm -rf build/recorded
	HILO_BIN_DIR=$(abspath $(BIN)) HILO_SCENARIO=$(abspath $(SCENARIO)) HILO_MODELS=$(abspath $(MODELS)) \
	HILO_RECORD_DIR=$(abspath build/recorded) \
	$(CARGO) test --release --workspace -- --test-threads 2

pytest: $(VENV)/.train models
	HILO_RECORDED_INPUTS=$(abspath build/recorded) $(PY) -m pytest models/tests -q

test: lint integration pytest

clean:
	rm -rf build out target
