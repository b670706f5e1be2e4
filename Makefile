# One-command set-up: every target creates the environment when it is missing.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean-venv

$(STAMP): setup.cfg pyproject.toml
	@if command -v apt-get >/dev/null 2>&1 && ! dpkg -s libusb-1.0-0 >/dev/null 2>&1; then \
		apt-get update -qq && apt-get install -y -qq libusb-1.0-0 libgomp1; fi
	@# a C compiler builds CMG-Net's native CPU kernels on first use; without one it runs PyTorch-only
	@if ! command -v cc >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then \
		(apt-get update -qq && apt-get install -y -qq gcc) || echo "no C compiler: CMG-Net will run its PyTorch paths"; fi
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip setuptools wheel
	$(PY) -m pip install -q torch==2.13.0
	@rm -rf *.egg-info  # stale metadata would hide new entry points
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cmgpipe reconstruct --shape fandisk --noise 0.006 -o out/demo

lint: $(STAMP)
	VENV=$(VENV) bash .ci/lint

test: lint
	$(PY) -m pytest -q tests

bench: $(STAMP)
	$(PY) benchmarks/pipeline_speed.py
	$(PY) benchmarks/denoise_quality.py

clean-venv:
	rm -rf $(VENV)
