# usview: every target sets up its own environment (PyTorch 2.13.0 for tch, outside the repo,
# created on first use by scripts/env.sh) so a fresh clone needs nothing but `make <target>`.
SHELL := /bin/bash
ENV := source scripts/env.sh
BIN := target/release/usview

.PHONY: setup build test lint fmt phantom-previews clean-env acquire

## setup: create the PyTorch 2.13.0 environment (~/.cache/usview/torch-2.13.0) if missing
setup:
	@$(ENV) && python3 -c 'import torch; print("usview: libtorch", torch.__version__, "at", torch.__path__[0])'

## build: release build of the usview binary (rpath to libtorch embedded)
build:
	@$(ENV) && cargo build --release

## test: the whole test suite (unit, integration, Python cross-checks), release profile
test:
	@$(ENV) && cargo build --release && cargo test --release

## lint: formatting and clippy
lint:
	@$(ENV) && cargo fmt --check && cargo clippy --release --all-targets -- -D warnings

fmt:
	@$(ENV) && cargo fmt

## phantom-previews: label previews of the training and test phantoms under docs/images/phantoms/
phantom-previews: build
	@mkdir -p docs/images/phantoms data/generated
	@for s in 1 2 3 4 5 6 7 8 9 10 11 12 101 102 103 104; do \
	  $(BIN) phantom --seed $$s --out data/generated/phantom-$$s.nii.gz --preview docs/images/phantoms/seed-$$s.png || exit 1; done

## clean-env: remove the PyTorch environment (the next target recreates it)
clean-env:
	rm -rf $${USVIEW_TORCH_ENV:-$$HOME/.cache/usview/torch-2.13.0}

## acquire: the main job, the closed loop on shipped defaults
acquire: build
	@$(BIN) acquire --robot-sim

## weights/dqn-a4c.safetensors: train the shipped probe-adjustment agent from scratch (Double DQN,
## configs/rl.toml, seeds 1-12, best on validation seeds 101-105) and copy its best weights + config
weights/dqn-a4c.safetensors: configs/rl.toml configs/priors-a4c.toml
	@$(ENV) && cargo build --release
	@rm -rf runs/rl-dqn-a4c
	@$(ENV) && $(BIN) train-rl --config configs/rl.toml --priors configs/priors-a4c.toml --out runs/rl-dqn-a4c --threads 1
	@mkdir -p weights && cp runs/rl-dqn-a4c/best.safetensors weights/dqn-a4c.safetensors && cp runs/rl-dqn-a4c/best.toml weights/dqn-a4c.toml
	@$(ENV) && $(BIN) eval-rl --weights weights/dqn-a4c.safetensors --phantom-seeds 106..120 --episodes 300 --json runs/rl-dqn-a4c/eval-test-apex.json
