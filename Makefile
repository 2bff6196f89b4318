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

# The shipped models (trained by `make train`, committed) and the data they are trained on.
ONNX := models/onnx
COMMAND_MODEL := $(ONNX)/wayformer-command.onnx
PASSIVE_MODEL := $(ONNX)/wayformer-passive.onnx
DATA := data
TRAIN_DATA := $(DATA)/grid-s1 $(DATA)/grid-s2 $(DATA)/ingolstadt7-s1
HELDOUT := $(DATA)/bologna_acosta-s1
# Co-training's round 0 (docs/cotraining.md): SUMO's drivers on the grid and four RESCO networks.
COTRAIN_DATA := $(TRAIN_DATA) $(DATA)/cologne8-s1 $(DATA)/arterial4x4-s1 $(DATA)/grid4x4-s1
COTRAIN_OUT := build/cotrain
COTRAIN_ARGS ?=
TRAIN_OUT := build/train
# Scenarios by name (README "Scenarios"): RESCO networks from the sumo-rl package, vendored ones.
INGOLSTADT := resco:ingolstadt7
ACOSTA := scenarios/third_party/bologna_acosta/run.sumocfg
RECORD := $(BIN)/hilo-sumo record --no-progress

.PHONY: demo test build scenario models lint unit integration pytest clean help data train export-models ship eval bench benches soak networks cotrain cotrain-ci

help:
	@echo "make demo   set up everything, then run the default scenario ($(STEPS) steps) with the trained model"
	@echo "make test   set up everything, then run every test (lint, unit, integration, Python)"
	@echo "make data   record the training and held-out data (SUMO's drivers, through hilod)"
	@echo "make train  record the data if needed, train the passive model, export it with its card"
	@echo "make cotrain  co-train the command model (rounds: build/cotrain/cotraining.{md,png}), ship it with its card"
	@echo "make eval   closed- and open-loop evaluation table (out/eval/table.{md,json,png})"
	@echo "make networks  every RESCO network, bologna_acosta and the grid, 4 controllers (out/networks/)"
	@echo "make bench  latency benchmark (out/bench/bench.{json,png}); BENCH_ARGS=... passes flags"
	@echo "make soak   one simulated hour with the model: memory and open files (out/soak/soak.{json,csv})"

$(VENV)/.runtime: requirements/runtime.txt requirements/scenarios.txt
	test -x $(PY) || $(PY_BOOT) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q -r requirements/runtime.txt
	$(PY) -m pip install --disable-pip-version-check -q --no-deps -r requirements/scenarios.txt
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
	$(BIN)/hilo-sumo run --scenario $(SCENARIO) --steps $(STEPS) --out out/demo --model $(COMMAND_MODEL)

# Recorded data (docs/dataset.md): SUMO's own drivers, features written by hilod itself.
# Trained on the default scenario (two seeds) and ingolstadt7, every other scene perturbed (how to
# get back to the lane); bologna_acosta is held out, recorded as it happened.
$(DATA)/grid-s%/manifest.json: $(SCENARIO) | build
	rm -rf $(DATA)/grid-s$*
	$(RECORD) --scenario $(SCENARIO) --steps 3000 --seed $* --perturb --out $(DATA)/grid-s$*

$(DATA)/ingolstadt7-s1/manifest.json: | build
	rm -rf $(DATA)/ingolstadt7-s1
	$(RECORD) --scenario $(INGOLSTADT) --steps 15000 --seed 1 --perturb --out $(DATA)/ingolstadt7-s1

$(DATA)/bologna_acosta-s1/manifest.json: | build
	rm -rf $(DATA)/bologna_acosta-s1
	$(RECORD) --scenario $(ACOSTA) --steps 3000 --seed 1 --out $(DATA)/bologna_acosta-s1

$(DATA)/cologne8-s1/manifest.json $(DATA)/arterial4x4-s1/manifest.json $(DATA)/grid4x4-s1/manifest.json: | build
	rm -rf $(@D)
	$(RECORD) --scenario resco:$(patsubst %-s1,%,$(notdir $(@D))) --steps 6000 --seed 1 --perturb --out $(@D)

data: $(addsuffix /manifest.json,$(COTRAIN_DATA) $(HELDOUT))

# The passive model (the command model is co-trained: `make cotrain`), then held-out evaluation,
# export, card.
train: $(VENV)/.train data
	mkdir -p $(TRAIN_OUT)
	cd models && ../$(PY) -m hilo_models.train --variant passive --config default --seed 0 --threads 1 \
	    --data $(addprefix ../,$(TRAIN_DATA)) --out ../$(TRAIN_OUT)/passive.pt --plots ../$(TRAIN_OUT) \
	    > ../$(TRAIN_OUT)/passive.log 2>&1 || { tail -20 ../$(TRAIN_OUT)/passive.log; exit 1; }
	tail -n 1 $(TRAIN_OUT)/passive.log
	$(MAKE) export-models

# Export a checkpoint ($(TRAIN_OUT)/passive.pt, $(COTRAIN_OUT)/command.pt) with its held-out metrics
# as the shipped model, and write its model card.
export-models: $(VENV)/.train $(HELDOUT)/manifest.json
	$(MAKE) ship VARIANT=passive CHECKPOINT=$(TRAIN_OUT)/passive.pt

VARIANT ?= passive
CHECKPOINT ?= $(TRAIN_OUT)/passive.pt
ship: $(VENV)/.train $(HELDOUT)/manifest.json
	mkdir -p $(ONNX)
	cd models && \
	  ../$(PY) -m hilo_models.export --variant $(VARIANT) --checkpoint ../$(CHECKPOINT) \
	    --out ../$(CHECKPOINT:.pt=.onnx) && \
	  ../$(PY) -m hilo_models.evaluate --data ../$(HELDOUT) --model $(VARIANT)=../$(CHECKPOINT:.pt=.onnx) \
	    --commands runtime,hindsight,none --json ../$(CHECKPOINT:.pt=-heldout.json) && \
	  ../$(PY) -m hilo_models.export --variant $(VARIANT) --checkpoint ../$(CHECKPOINT) \
	    --metrics-json ../$(CHECKPOINT:.pt=-heldout.json) --out ../$(ONNX)/wayformer-$(VARIANT).onnx && \
	  ../$(PY) -m hilo_models.card --onnx ../$(ONNX)/wayformer-$(VARIANT).onnx \
	    --out ../$(ONNX)/wayformer-$(VARIANT).md --latency

# Hybrid co-training (scripts/cotrain.py): round 0 imitates SUMO's drivers, each later round
# records the previous model driving with expert labels, aggregates and fine-tunes; every round is
# evaluated closed loop on the grid and the held-out cities. Resumes where an earlier run stopped.
# The last round's model is shipped as the command model, with its card.
cotrain: build $(SCENARIO) $(VENV)/.train $(addsuffix /manifest.json,$(COTRAIN_DATA) $(HELDOUT))
	$(PY) scripts/cotrain.py --out $(COTRAIN_OUT) --base-data $(COTRAIN_DATA) --heldout-data $(HELDOUT) \
	  --grid $(SCENARIO) --bin-dir $(BIN) --eval-budget-ms 1000 $(COTRAIN_ARGS)
	$(MAKE) ship VARIANT=command CHECKPOINT=$(COTRAIN_OUT)/command.pt

# One tiny round end to end for the tests: record (SUMO's drivers, then the round-0 model with
# expert labels), train, export, parity, evaluate; scripts/test_cotrain.py checks its report.
COTRAIN_CI := build/cotrain-ci
cotrain-ci: build $(SCENARIO) $(VENV)/.train
	rm -rf $(COTRAIN_CI)
	$(RECORD) --log warn --scenario $(SCENARIO) --steps 300 --seed 1 --perturb --out $(COTRAIN_CI)/grid-s1
	$(RECORD) --log warn --scenario $(ACOSTA) --steps 200 --seed 1 --out $(COTRAIN_CI)/bologna_acosta-s1
	$(PY) scripts/cotrain.py --recipe tiny --out $(COTRAIN_CI)/run --base-data $(COTRAIN_CI)/grid-s1 \
	  --heldout-data $(COTRAIN_CI)/bologna_acosta-s1 --grid $(SCENARIO) --bin-dir $(BIN) > $(COTRAIN_CI)/cotrain.log 2>&1 \
	  || { tail -30 $(COTRAIN_CI)/cotrain.log; exit 1; }

eval: build $(SCENARIO) $(VENV)/.train $(HELDOUT)/manifest.json
	$(PY) scripts/eval.py --out out/eval --steps $(STEPS) --command-model $(COMMAND_MODEL) \
	  --passive-model $(PASSIVE_MODEL) --heldout-data $(HELDOUT) --bin-dir $(BIN) $(EVAL_ARGS)

# Every network a user is likely to try first (README "Scenarios"), driven by SUMO's drivers, the
# expert and both shipped models, all vehicles controlled: out/networks/table.{md,json,png}.
RESCO := arterial4x4 cologne1 cologne3 cologne8 grid4x4 ingolstadt1 ingolstadt7 ingolstadt21
comma := ,
NETWORKS := $(subst $() ,$(comma),$(foreach n,$(RESCO),$(n)=resco:$(n)) bologna_acosta=$(ACOSTA) grid=$(SCENARIO))
NETWORK_STEPS ?= 1000
networks: build $(SCENARIO) $(VENV)/.train
	$(PY) scripts/eval.py --out out/networks --steps $(NETWORK_STEPS) --scenarios $(NETWORKS) \
	  --command-model $(COMMAND_MODEL) --passive-model $(PASSIVE_MODEL) --skip-open-loop --bin-dir $(BIN)

# Models exported for the tests: untrained command-conditioned Wayformers (two seeds: two different
# files for the swap test) and one with a deliberately wrong schema, which hilod must refuse.
$(MODELS)/wayformer-untrained.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant command --seed 0 --out ../$@

$(MODELS)/bad-schema.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant bad-schema --out ../$@

$(MODELS)/wayformer-untrained-seed1.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant command --seed 1 --out ../$@

# A deliberately slow model for the budget benchmarks and tests: the command Wayformer at d_model
# 160 with 3 latent self-attention and 3 decoder layers, untrained (measured ~10.7x slower than the
# shipped one at 300 agents: 47.8 vs 4.46 ms, one ORT thread).
$(MODELS)/wayformer-slow.onnx: $(VENV)/.train $(wildcard models/hilo_models/*.py)
	mkdir -p $(MODELS)
	cd models && ../$(PY) -m hilo_models.export --variant command --seed 0 --size d_model=160 \
	  --size n_latent_self_layers=3 --size n_decoder_layers=3 --out ../$@

models: $(MODELS)/wayformer-untrained.onnx $(MODELS)/wayformer-untrained-seed1.onnx $(MODELS)/bad-schema.onnx \
  $(MODELS)/wayformer-slow.onnx

# The latency benchmark (README "Benchmarks"): scale, sessions, budget under load, real SUMO,
# transports, the Python TraCI baseline -> out/bench/bench.{json,png}.
BENCH_ARGS ?=
bench: build $(SCENARIO) models
	$(BIN)/hilo-bench --scenario $(SCENARIO) --model $(COMMAND_MODEL) --slow-model $(MODELS)/wayformer-slow.onnx \
	  --swap-model $(PASSIVE_MODEL) $(BENCH_ARGS)

# The soak run (docs/soak.md): one simulated hour with the model, memory and open files of both
# processes sampled -> out/soak/soak.{json,csv}. On RESCO cologne1, whose traffic stays level over
# its hour; SOAK_SCENARIO=... another, SOAK_ARGS=... passes flags (e.g. --steps, --control).
SOAK_SCENARIO ?= resco:cologne1
SOAK_ARGS ?=
soak: build
	$(BIN)/hilo-soak --scenario $(SOAK_SCENARIO) --model $(COMMAND_MODEL) $(SOAK_ARGS)

lint: $(VENV)/.runtime
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings

# Unit and integration tests (real hilod, real hilo-sumo, real SUMO, real shared memory).
integration: build $(SCENARIO) models
	rm -rf build/dumped-inputs
	HILO_BIN_DIR=$(abspath $(BIN)) HILO_SCENARIO=$(abspath $(SCENARIO)) HILO_MODELS=$(abspath $(MODELS)) \
	HILO_DUMP_DIR=$(abspath build/dumped-inputs) HILO_DATASET_DIR=$(abspath build/dataset-ci) \
	$(CARGO) test --release --workspace -- --test-threads 2

# Python tests, on the inputs and the small dataset the integration tests recorded: parity on
# real inputs, and the tiny training configuration (loss falls, export, parity).
pytest: $(VENV)/.train models cotrain-ci
	HILO_DUMPED_INPUTS=$(abspath build/dumped-inputs) HILO_DATASET=$(abspath build/dataset-ci) \
	HILO_COTRAIN_REPORT=$(abspath $(COTRAIN_CI)/run/report.json) \
	$(PY) -m pytest models/tests scripts -q

# The criterion benches with a short measurement time: they stay compiling and honest in CI
# (figures from full runs: README "Benchmarks", docs/ort-tuning.md).
QUICK_BENCH := --warm-up-time 0.1 --measurement-time 0.3 --sample-size 10 --noplot
benches: build models
	$(CARGO) bench -p hilo-daemon --bench featurize --bench planner --bench model -- $(QUICK_BENCH)
	$(CARGO) bench -p hilo-wire --bench request_write -- $(QUICK_BENCH)

test: lint integration pytest benches

clean:
	rm -rf build out target
