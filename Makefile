# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
DEMO_OUT ?= demo_out
PYTEST_ARGS ?=

export PYOPENGL_PLATFORM ?= egl

.PHONY: install theseus demo demo-network compare compare-network test bench gpu-check clean

install: $(STAMP)

# CPU torch is pinned and installed first: an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $@

# Optional: the theseus reference backend of the weighted PnP (its tests skip without it).
theseus: $(STAMP)
	dpkg -s libsuitesparse-dev >/dev/null 2>&1 || (apt-get update -qq && apt-get install -y -qq libsuitesparse-dev)
	$(BIN)/python -m pip install -q scikit-sparse==0.4.16
	$(BIN)/python -m pip install -q --no-build-isolation theseus-ai==0.2.3 torchlie torchkin semantic-version

# Uses the shipped checkpoint when present; `segpose demo --out DIR` without --pretrained trains it
# (README: the command that reproduces train/pretrained/demo.pt).
PRETRAINED ?= train/pretrained/demo.pt

demo: $(STAMP)
	$(BIN)/segpose demo --out $(DEMO_OUT) $(if $(wildcard $(PRETRAINED)),--pretrained $(PRETRAINED))

# Reproduces train/pretrained/demo.pt from scratch (about 9 h on one core here; resumable: re-run
# the same command): the demo recipe's 24 epochs on 6000 images, then the same run resumed to 50
# epochs and then to 100, two warm restarts, each with its own decays (docs/training.md).
DEMO_NET_OUT ?= demo_network

demo-network: $(STAMP)
	$(BIN)/segpose --threads 1 demo --out $(DEMO_NET_OUT) --n-train 6000
	$(BIN)/segpose --threads 1 train demo --data $(DEMO_NET_OUT)/data --out $(DEMO_NET_OUT)/train --resume --epochs 50
	$(BIN)/segpose --threads 1 train demo --data $(DEMO_NET_OUT)/data --out $(DEMO_NET_OUT)/train --resume --epochs 100
	$(BIN)/segpose export $(DEMO_NET_OUT)/train/checkpoint.pt $(DEMO_NET_OUT)/demo.pt

# Baseline vs end-to-end fine-tuned, B-10 vs wpnp (and wpnp-oracle, the same refinement weighted by
# the true keypoint errors: the headroom of better weights), from the demo's checkpoint -> docs/results.md,
# at the authors' keypoint-confidence threshold (COMPARE_CONF=0 relaxes it). With the shipped
# fine-tuned network (FINETUNED) it is evaluated as it is (minutes); without it, `segpose compare`
# first fine-tunes for 6000 samples with train/recipes/e2e_demo.toml.
COMPARE_CONF ?=
FINETUNED ?= train/pretrained/demo_e2e.pt

compare: $(STAMP)
	$(BIN)/segpose compare --baseline $(DEMO_OUT)/train/checkpoint.pt --data $(DEMO_OUT)/data \
		--out $(DEMO_OUT)/compare --strategies B-10,wpnp,wpnp-oracle $(if $(COMPARE_CONF),--conf-threshold $(COMPARE_CONF)) $(if $(wildcard $(FINETUNED)),--finetuned $(FINETUNED))

# Reproduces train/pretrained/demo_e2e.pt: the demo checkpoint fine-tuned end to end with
# train/recipes/e2e_demo_full.toml (60,000 samples: about 2.5 h on one core here, under 2 h with `--threads 2`
# on two; resumable: re-run the same command).
COMPARE_NET_OUT ?= compare_network

compare-network: $(STAMP)
	test -f $(DEMO_OUT)/train/checkpoint.pt || $(MAKE) demo
	$(BIN)/segpose --threads 1 finetune $(DEMO_OUT)/train/checkpoint.pt e2e_demo_full --data $(DEMO_OUT)/data \
		--out $(COMPARE_NET_OUT) --resume
	$(BIN)/segpose export $(COMPARE_NET_OUT)/checkpoint.pt $(COMPARE_NET_OUT)/demo_e2e.pt

test: $(STAMP)
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m pytest tests/benchmarks --benchmark-enable --benchmark-only \
		--benchmark-columns=min,mean,median,ops,rounds --benchmark-sort=name $(PYTEST_ARGS)

# On a machine with CUDA: training and inference speed, and the weighted PnP's gradients there
# (tools/gpu_check.py; a few minutes). Not part of `make test`: CI has no GPU.
GPU_CHECK_OUT ?= gpu_check.json

gpu-check: $(STAMP)
	$(BIN)/python tools/gpu_check.py --out $(GPU_CHECK_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .benchmarks
