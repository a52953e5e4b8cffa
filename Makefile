# Two commands for a fresh machine: `make demo` and `make test` (see README).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev

.PHONY: demo test test-avx2 setup setup-dev clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit("iimdepth needs Python >= 3.11; this $(PYTHON) is " + sys.version.split()[0] + ": make ... PYTHON=python3.11" if sys.version_info < (3, 11) else 0)'
	$(PYTHON) -m venv $(VENV)
	# torch first and pinned: the CPU wheel on disk; a looser request pulls a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e .
	touch $@

$(DEV_STAMP): $(STAMP)
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

setup: $(STAMP)
setup-dev: $(DEV_STAMP)

demo: $(STAMP)
	$(BIN)/iimdepth run --out demo_out

test: $(DEV_STAMP)
	$(BIN)/python -m pytest -q

# The suite as an AVX2-only CPU sees it, on any x86-64 machine (an AMX one included): fp32 paths forced,
# oneDNN and ATen limited to AVX2 kernels. Run it before committing a change to models, inference,
# training or their tests on an AMX machine.
test-avx2: $(DEV_STAMP)
	IIMDEPTH_FP32=1 ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 $(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) demo_out
