# usview: every target sets up its own environment (PyTorch 2.13.0 for tch, outside the repo,
# created on first use by scripts/env.sh) so a fresh clone needs nothing but `make <target>`.
SHELL := /bin/bash
ENV := source scripts/env.sh
BIN := target/release/usview

.PHONY: setup build test lint doc ci fmt phantom-previews clean-env acquire seg-data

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

## doc: the API documentation, warnings denied (broken links fail)
doc:
	@$(ENV) && RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --release

## ci: what .ci/run runs on a clean clone: lint, documentation, the whole suite
ci: lint doc test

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

## weights/srg-yolo11n-seg.safetensors and weights/yolo11n-seg.safetensors: the shipped segmenters
## (configs/srg-n.toml = the baseline configs/seg-n.toml plus the paper's SRG module; everything else is
## identical, seed 0). Stages (docs/seg-benchmark.md, docs/acquire.md "Session 21"):
##  1. converged protocol: 8 epochs, batch 8, on seg-loop-train (3215 frames of phantoms 1-12, the
##     loop's views included), model selection on phantoms 101-105 (runs/*-conv; SRG on 2 threads,
##     ~1.5 h on 2 cores; the shipped SRG run did its first 3 epochs on 1 thread, so its bytes differ
##     slightly from a 2-thread run);
##  2. fine-tune 1, sliver views: 2 epochs from stage 1 on seg-sm-train (half of seg-ft-train plus 900
##     views with a chamber sliver of 40-190 px, `simulate --small-chamber-px`) (runs/*-sm);
##  3. fine-tune 2, severe starts: 2 epochs from stage 2 on seg-sv-train (the frames the loop visits from
##     severe starts on the training phantoms, the sliver views, a quarter of seg-ft-train) (runs/*-sv);
##  4. fine-tune 3, anatomies: 2 epochs from stage 3 on seg-an-train (the same kinds of views and loop
##     visits drawn from 100 anatomies, phantoms 1-100, instead of 12) (runs/*-an);
##  5. SRG-YOLO only, 224 px: 2 epochs from stage 4 on seg-an-train at `imgsz = 224` (configs/srg-n-224.toml,
##     runs/srg-n-224; the loop renders at the segmenter's size: issue 13's rate on AVX2-only CPUs);
## then copy the last stage's best weights + config (SRG: stage 5, YOLO11n: stage 4, at 256 px) and
## evaluate them on the test sets of phantoms 106-120.
## (The paper's 15-epoch protocol: configs/protocol-15ep/.)
SEG_DATA := data/generated
SEG_TESTS := seg-test106 seg-special106 seg-random106 seg-visit106 seg-small106
# the stages' weights are kept (make would delete a pattern chain's intermediate files)
.PRECIOUS: runs/%-n-sm/best.safetensors runs/%-n-sv/best.safetensors runs/%-n-an/best.safetensors runs/srg-n-224/best.safetensors
runs/srg-n-conv/best.safetensors:
	@$(BIN) train-seg --config configs/srg-n.toml --data $(SEG_DATA)/seg-loop-train.mcap --val $(SEG_DATA)/seg-loop-val.mcap \
	  --out runs/srg-n-conv --seed 0 --threads 2
runs/seg-n-conv/best.safetensors:
	@$(BIN) train-seg --config configs/seg-n.toml --data $(SEG_DATA)/seg-loop-train.mcap --val $(SEG_DATA)/seg-loop-val.mcap \
	  --out runs/seg-n-conv --seed 0 --threads 1
runs/%-n-sm/best.safetensors: runs/%-n-conv/best.safetensors
	@$(BIN) train-seg --config configs/$*-n.toml --data $(SEG_DATA)/seg-sm-train.mcap --val $(SEG_DATA)/seg-sm-val.mcap \
	  --out runs/$*-n-sm --epochs 2 --init-weights runs/$*-n-conv/best.safetensors --seed 0 --threads 1
runs/%-n-sv/best.safetensors: runs/%-n-sm/best.safetensors $(SEG_DATA)/seg-sv-train.mcap
	@$(BIN) train-seg --config configs/$*-n.toml --data $(SEG_DATA)/seg-sv-train.mcap --val $(SEG_DATA)/seg-sv-val.mcap \
	  --out runs/$*-n-sv --epochs 2 --init-weights runs/$*-n-sm/best.safetensors --seed 0 --threads 1
runs/%-n-an/best.safetensors: runs/%-n-sv/best.safetensors $(SEG_DATA)/seg-an-train.mcap
	@$(BIN) train-seg --config configs/$*-n.toml --data $(SEG_DATA)/seg-an-train.mcap --val $(SEG_DATA)/seg-sv-val.mcap \
	  --out runs/$*-n-an --epochs 2 --init-weights runs/$*-n-sv/best.safetensors --seed 0 --threads 1
runs/srg-n-224/best.safetensors: runs/srg-n-an/best.safetensors $(SEG_DATA)/seg-an-train.mcap
	@$(BIN) train-seg --config configs/srg-n-224.toml --data $(SEG_DATA)/seg-an-train.mcap --val $(SEG_DATA)/seg-sv-val.mcap \
	  --out runs/srg-n-224 --epochs 2 --init-weights runs/srg-n-an/best.safetensors --seed 0 --threads 1
weights/srg-yolo11n-seg.safetensors: configs/srg-n.toml configs/srg-n-224.toml
	@$(MAKE) --no-print-directory seg-data
	@rm -rf runs/srg-n-conv runs/srg-n-sm runs/srg-n-sv runs/srg-n-an runs/srg-n-224 $(SEG_DATA)/seg-an-train.mcap
	@$(MAKE) --no-print-directory runs/srg-n-224/best.safetensors
	@mkdir -p weights && cp runs/srg-n-224/best.safetensors $@ && cp runs/srg-n-224/best.toml weights/srg-yolo11n-seg.toml
	@for d in $(SEG_TESTS); do \
	  $(BIN) eval-seg --weights $@ --data $(SEG_DATA)/$$d.mcap --json runs/srg-n-224/eval-$$d.json --threads 1; done
weights/yolo11n-seg.safetensors: configs/seg-n.toml
	@$(MAKE) --no-print-directory seg-data
	@rm -rf runs/seg-n-conv runs/seg-n-sm runs/seg-n-sv runs/seg-n-an $(SEG_DATA)/seg-sv-train.mcap
	@$(MAKE) --no-print-directory runs/seg-n-an/best.safetensors
	@mkdir -p weights && cp runs/seg-n-an/best.safetensors $@ && cp runs/seg-n-an/best.toml weights/yolo11n-seg.toml
	@for d in $(SEG_TESTS); do \
	  $(BIN) eval-seg --weights $@ --data $(SEG_DATA)/$$d.mcap --json runs/seg-n-an/eval-$$d.json --threads 1; done

## seg-data: the segmenter's converged training set and its validation and test sets (docs/seg-benchmark.md,
## "Converged protocol"). Training frames come from the training phantoms 1-12 only: the protocol's 415
## near-A4C views, near-A4C views through shifted windows, wide views up to 60 deg, special-case frames,
## and the frames the closed loop visits from every start level (run logs of `acquire` with ideal
## perception and with the shipped segmenter: a run log is a dataset). Validation (model selection):
## phantoms 101-105; test: phantoms 106-120 (near-A4C, special case, random views, loop-visited frames).
SEG_LOOP := $(SEG_DATA)/loop
# the segmenter whose loop runs went into the training set: the 15-epoch SRG-YOLO of commit 581d660
# (taken from git history; where the clone has no history, the shipped one, which changes the data)
SEG_VISIT_COMMIT := 581d660
seg-data: build
	@mkdir -p $(SEG_LOOP)
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 415 --seed 1 --out $(SEG_DATA)/seg-train.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 500 --shift-mm 10 --seed 11 --out $(SEG_LOOP)/train-near-shift.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views random --max-angle-deg 60 --count 500 --shift-mm 10 --seed 12 --out $(SEG_LOOP)/train-wide.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views near-a4c --count 250 --shift-mm 10 --special-case --seed 13 --out $(SEG_LOOP)/train-special.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 1..12 --episodes 48 --perception labels --seed 101 --max-tilt-deg 80 --out $(SEG_LOOP)/train-visit-labels.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 1..12 --episodes 24 --perception labels --init-max-deg 60 --seed 102 --max-tilt-deg 80 --out $(SEG_LOOP)/train-visit-wide.mcap
	@git show $(SEG_VISIT_COMMIT):weights/srg-yolo11n-seg.safetensors > $(SEG_LOOP)/srg-15ep.safetensors 2>/dev/null && \
	  git show $(SEG_VISIT_COMMIT):weights/srg-yolo11n-seg.toml > $(SEG_LOOP)/srg-15ep.toml 2>/dev/null || \
	  { cp weights/srg-yolo11n-seg.safetensors $(SEG_LOOP)/srg-15ep.safetensors; cp weights/srg-yolo11n-seg.toml $(SEG_LOOP)/srg-15ep.toml; }
	@$(BIN) acquire --robot-sim --phantom-seeds 1..12 --episodes 48 --perception seg --seg-weights $(SEG_LOOP)/srg-15ep.safetensors --seed 103 --max-tilt-deg 80 --out $(SEG_LOOP)/train-visit-seg.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-train.mcap --data $(SEG_LOOP)/train-near-shift.mcap --data $(SEG_LOOP)/train-wide.mcap \
	  --data $(SEG_LOOP)/train-special.mcap --data $(SEG_LOOP)/train-visit-labels.mcap --data $(SEG_LOOP)/train-visit-wide.mcap \
	  --data $(SEG_LOOP)/train-visit-seg.mcap --every 1,1,1,1,3,3,3 --out $(SEG_DATA)/seg-loop-train.mcap --json $(SEG_LOOP)/train.json
	@$(BIN) simulate --phantom-seeds 101..105 --views near-a4c --count 60 --shift-mm 10 --seed 21 --out $(SEG_LOOP)/val-near.mcap
	@$(BIN) simulate --phantom-seeds 101..105 --views random --max-angle-deg 60 --count 40 --shift-mm 10 --seed 22 --out $(SEG_LOOP)/val-wide.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 101..105 --episodes 15 --perception labels --seed 23 --max-tilt-deg 80 --out $(SEG_LOOP)/val-visit.mcap
	@$(BIN) merge-data --data $(SEG_LOOP)/val-near.mcap --data $(SEG_LOOP)/val-wide.mcap --data $(SEG_LOOP)/val-visit.mcap \
	  --every 1,1,4 --out $(SEG_DATA)/seg-loop-val.mcap --json $(SEG_LOOP)/val.json
	@$(BIN) simulate --phantom-seeds 1..12 --views random --count 600 --seed 13 --out $(SEG_LOOP)/train-random.mcap
	@$(BIN) simulate --phantom-seeds 101..105 --views random --count 40 --seed 23 --out $(SEG_LOOP)/val-random.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-loop-train.mcap --data $(SEG_LOOP)/train-random.mcap --every 2,1 --out $(SEG_DATA)/seg-ft-train.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-loop-val.mcap --data $(SEG_LOOP)/val-random.mcap --out $(SEG_DATA)/seg-ft-val.mcap
	@$(BIN) simulate --phantom-seeds 106..120 --views near-a4c --count 100 --seed 31 --out $(SEG_DATA)/seg-test106.mcap
	@$(BIN) simulate --phantom-seeds 106..120 --views near-a4c --count 145 --special-case --seed 32 --out $(SEG_DATA)/seg-special106.mcap
	@$(BIN) simulate --phantom-seeds 106..120 --views random --count 100 --seed 33 --out $(SEG_DATA)/seg-random106.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 106..120 --episodes 30 --perception labels --seed 34 --max-tilt-deg 80 --out $(SEG_LOOP)/test-visit.mcap
	@$(BIN) merge-data --data $(SEG_LOOP)/test-visit.mcap --every 3 --out $(SEG_DATA)/seg-visit106.mcap
	@$(BIN) simulate --phantom-seeds 1..12 --views random --max-angle-deg 90 --shift-mm 10 --small-chamber-px 40..190 --count 900 --seed 14 --out $(SEG_LOOP)/train-small.mcap
	@$(BIN) simulate --phantom-seeds 101..105 --views random --max-angle-deg 90 --shift-mm 10 --small-chamber-px 40..190 --count 60 --seed 24 --out $(SEG_LOOP)/val-small.mcap
	@$(BIN) simulate --phantom-seeds 106..120 --views random --max-angle-deg 90 --shift-mm 10 --small-chamber-px 40..190 --count 150 --seed 35 --out $(SEG_DATA)/seg-small106.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-ft-train.mcap --data $(SEG_LOOP)/train-small.mcap --every 2,1 --out $(SEG_DATA)/seg-sm-train.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-ft-val.mcap --data $(SEG_LOOP)/val-small.mcap --out $(SEG_DATA)/seg-sm-val.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 1..12 --episodes 48 --start-level severe --max-tilt-deg 80 --seed 104 --perception labels --out $(SEG_LOOP)/train-visit-severe-labels.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 101..105 --episodes 15 --start-level severe --max-tilt-deg 80 --seed 25 --perception labels --out $(SEG_LOOP)/val-visit-severe.mcap
	@$(BIN) merge-data --data $(SEG_DATA)/seg-sm-val.mcap --data $(SEG_LOOP)/val-visit-severe.mcap --every 1,3 --out $(SEG_DATA)/seg-sv-val.mcap

## seg-sv-train: the severe-start set of the last fine-tune (docs/acquire.md, "Session 21"): the frames the
## loop visits from severe starts on the training phantoms, with ideal perception and with the plain
## segmenter after its small-chamber fine-tune (runs/seg-n-sm, trained by the yolo11n-seg target), plus the
## small-chamber views and a quarter of seg-ft-train
$(SEG_DATA)/seg-sv-train.mcap: runs/seg-n-sm/best.safetensors
	@$(BIN) acquire --robot-sim --phantom-seeds 1..12 --episodes 48 --start-level severe --max-tilt-deg 80 --seed 104 \
	  --seg-weights runs/seg-n-sm/best.safetensors --out $(SEG_LOOP)/train-visit-severe-seg.mcap
	@$(BIN) merge-data --data $(SEG_LOOP)/train-visit-severe-labels.mcap --data $(SEG_LOOP)/train-visit-severe-seg.mcap \
	  --data $(SEG_LOOP)/train-small.mcap --data $(SEG_DATA)/seg-ft-train.mcap --every 4,4,1,4 --out $@

## seg-an-train: the anatomy fine-tune's set (docs/seg-benchmark.md, "Anatomy fine-tune"). The segmenter's
## training anatomies are phantoms 1-100 (the paper's segmenter learnt from 465 clinical images of many
## patients, not from the 12 volumes of its simulator; the agent keeps 1-12); selection stays on 101-105 and
## every test on 106+. Near-A4C, wide, any-orientation, sliver and special-case views, and the frames the loop
## visits from severe starts (ideal perception and stage 3's SRG-YOLO: so the plain model's stage 4 needs the
## SRG's stage 3, as the SRG's stage 3 set needs the plain stage 2).
SEG_AN := $(SEG_DATA)/an
$(SEG_DATA)/seg-an-train.mcap: runs/srg-n-sv/best.safetensors
	@mkdir -p $(SEG_AN)
	@$(BIN) simulate --phantom-seeds 1..100 --views near-a4c --count 500 --shift-mm 10 --seed 41 --out $(SEG_AN)/near-shift.mcap
	@$(BIN) simulate --phantom-seeds 1..100 --views random --max-angle-deg 60 --count 400 --shift-mm 10 --seed 42 --out $(SEG_AN)/wide.mcap
	@$(BIN) simulate --phantom-seeds 1..100 --views random --count 300 --seed 43 --out $(SEG_AN)/random.mcap
	@$(BIN) simulate --phantom-seeds 1..100 --views random --max-angle-deg 90 --shift-mm 10 --small-chamber-px 40..190 --count 700 --seed 44 --out $(SEG_AN)/small.mcap
	@$(BIN) simulate --phantom-seeds 1..100 --views near-a4c --count 200 --shift-mm 10 --special-case --seed 45 --out $(SEG_AN)/special.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 1..100 --episodes 100 --start-level severe --max-tilt-deg 80 --seed 46 --perception labels --out $(SEG_AN)/visit-severe-labels.mcap
	@$(BIN) acquire --robot-sim --phantom-seeds 1..100 --episodes 100 --start-level severe --max-tilt-deg 80 --seed 47 \
	  --seg-weights runs/srg-n-sv/best.safetensors --out $(SEG_AN)/visit-severe-seg.mcap
	@$(BIN) merge-data --data $(SEG_AN)/near-shift.mcap --data $(SEG_AN)/wide.mcap --data $(SEG_AN)/random.mcap \
	  --data $(SEG_AN)/small.mcap --data $(SEG_AN)/special.mcap --data $(SEG_AN)/visit-severe-labels.mcap \
	  --data $(SEG_AN)/visit-severe-seg.mcap --every 3,2,1,1,1,10,6 --out $@ --json $(SEG_AN)/train.json
