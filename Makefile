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
## configs/rl.toml, seeds 1-12, best on validation seeds 101-105; ~3.5 min on the 2-core VM), copy its
## best weights + agent config + training config, evaluate on the test seeds 106-120 (docs/rl.md)
weights/dqn-a4c.safetensors: configs/rl.toml configs/priors-a4c.toml
	@$(ENV) && cargo build --release
	@rm -rf runs/rl-dqn-a4c
	@$(ENV) && $(BIN) train-rl --config configs/rl.toml --priors configs/priors-a4c.toml --out runs/rl-dqn-a4c --threads 1
	@mkdir -p weights && cp runs/rl-dqn-a4c/best.safetensors weights/dqn-a4c.safetensors && cp runs/rl-dqn-a4c/best.toml weights/dqn-a4c.toml
	@cp runs/rl-dqn-a4c/config.toml weights/dqn-a4c.train-config.toml
	@$(ENV) && $(BIN) eval-rl --weights weights/dqn-a4c.safetensors --phantom-seeds 106..120 --episodes 300 --json runs/rl-dqn-a4c/eval-test-apex.json
	@$(ENV) && $(BIN) eval-rl --weights weights/dqn-a4c.safetensors --phantom-seeds 106..120 --episodes 300 --init phantom-like --json runs/rl-dqn-a4c/eval-test-phantom-like.json

## weights/srg-yolo11n-seg.safetensors: train the shipped SRG-YOLO11n-seg (configs/srg-n.toml = the
## baseline's settings plus the paper's SRG module) on the same data, seed 0 (the best of seeds 0-2
## on validation: docs/seg-benchmark.md), copy its best weights + config, evaluate on the test and
## special-case sets
weights/srg-yolo11n-seg.safetensors: configs/srg-n.toml
	@$(ENV) && cargo build --release
	@mkdir -p $(SEG_DATA)
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 415 --seed 1 --out $(SEG_DATA)/seg-train.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 50 --seed 2 --out $(SEG_DATA)/seg-val.mcap
	@$(BIN) simulate --phantom-seeds 101..120 --views near-a4c --count 100 --seed 3 --out $(SEG_DATA)/seg-test.mcap
	@$(BIN) simulate --phantom-seeds 101..120 --views near-a4c --count 145 --special-case --seed 4 --out $(SEG_DATA)/seg-special.mcap
	@rm -rf runs/srg-n-256
	@$(BIN) train-seg --config configs/srg-n.toml --data $(SEG_DATA)/seg-train.mcap --val $(SEG_DATA)/seg-val.mcap \
	  --out runs/srg-n-256 --epochs 15 --batch 8 --seed 0 --threads 1
	@mkdir -p weights && cp runs/srg-n-256/best.safetensors weights/srg-yolo11n-seg.safetensors && cp runs/srg-n-256/best.toml weights/srg-yolo11n-seg.toml
	@$(BIN) eval-seg --weights weights/srg-yolo11n-seg.safetensors --data $(SEG_DATA)/seg-test.mcap --json runs/srg-n-256/eval-test.json --threads 1
	@$(BIN) eval-seg --weights weights/srg-yolo11n-seg.safetensors --data $(SEG_DATA)/seg-special.mcap --json runs/srg-n-256/eval-special.json --threads 1

## weights/yolo11n-seg.safetensors: train the shipped YOLO11n-seg baseline from scratch (configs/seg-n.toml,
## 415 near-A4C views of phantoms 1-12, validation 50 views, 15 epochs, batch 8, seed 0, 1 thread),
## copy its best weights + config, and evaluate them on 100 views of the test phantoms 101-120
SEG_DATA := data/generated
weights/yolo11n-seg.safetensors: configs/seg-n.toml
	@$(ENV) && cargo build --release
	@mkdir -p $(SEG_DATA)
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 415 --seed 1 --out $(SEG_DATA)/seg-train.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 50 --seed 2 --out $(SEG_DATA)/seg-val.mcap
	@$(BIN) simulate --phantom-seeds 101..120 --views near-a4c --count 100 --seed 3 --out $(SEG_DATA)/seg-test.mcap
	@rm -rf runs/seg-n-256
	@$(BIN) train-seg --config configs/seg-n.toml --data $(SEG_DATA)/seg-train.mcap --val $(SEG_DATA)/seg-val.mcap \
	  --out runs/seg-n-256 --epochs 15 --batch 8 --seed 0 --threads 1
	@mkdir -p weights && cp runs/seg-n-256/best.safetensors weights/yolo11n-seg.safetensors && cp runs/seg-n-256/best.toml weights/yolo11n-seg.toml
	@$(BIN) eval-seg --weights weights/yolo11n-seg.safetensors --data $(SEG_DATA)/seg-test.mcap --json runs/seg-n-256/eval-test.json --threads 1
