# toothbench: every target sets itself up (virtual environment, the project and its test extras, and
# the Debian libraries it needs) on a fresh machine.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.toothbench-installed
# scenes/suites/demo.toml reads its SSM from demo-out/
DEMO_OUT := demo-out
# libllvm19: Dr.Jit's fast LLVM backend (Debian's LLVM 15 crashes it; without 16+ Mitsuba falls back
# to scalar_rgb). libusb-1.0-0: Open3D's wheel will not import without it. libgl1, libegl1: off-screen
# VTK plots (contact sheets, error maps).
APT_PACKAGES := libllvm19 libusb-1.0-0 libgl1 libegl1

.PHONY: help setup system-deps demo test bench clean

help:
	@echo "make demo   procedural teeth and a contact sheet; an SSM; a rendered dataset reconstructed and scored, in $(DEMO_OUT)/"
	@echo "make test   run the test suite"
	@echo "make bench  run the benchmarks (JSON under bench/results/)"
	@echo "make setup  only set up: Debian packages (as root), $(VENV), the project with test extras"

setup: $(STAMP)

system-deps:
	@command -v dpkg-query >/dev/null || { echo "warning: not a Debian system; install $(APT_PACKAGES) or their equivalents yourself" >&2; exit 0; }; \
	missing=""; \
	for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "warning: Debian packages missing:$$missing; not root, so not installing them." >&2; \
	    echo "  without libllvm19 rendering falls back to scalar_rgb (2-3x slower); Open3D needs libusb-1.0-0." >&2; \
	    echo "  fix: sudo apt-get install$$missing" >&2; \
	  fi; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

demo: setup $(DEMO_OUT)/ssm26.npz
	$(BIN)/toothbench teeth sample --tooth 26,36,45 --n 4 --seed 0 --out $(DEMO_OUT)/teeth --resume
	$(BIN)/toothbench teeth sheet $(DEMO_OUT)/teeth --out $(DEMO_OUT)/teeth_sheet.png
	$(BIN)/toothbench suite scenes/suites/demo.toml --out $(DEMO_OUT)/run --resume
	@echo "demo: see $(DEMO_OUT)/teeth_sheet.png, $(DEMO_OUT)/run/report.html and $(DEMO_OUT)/run/summary.json"

# the demo suite reads its SSM from demo-out/ (scenes/suites/demo.toml)
$(DEMO_OUT)/ssm26.npz: | setup
	mkdir -p $(DEMO_OUT)
	$(BIN)/toothbench ssm build --tooth 26 --library procedural:12 --z-percentile 20 --out $@

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	mkdir -p bench/results
	$(BIN)/python bench/realism.py --out bench/results/realism.json
	$(BIN)/python bench/metrics.py --out bench/results/metrics.json
	$(BIN)/python bench/render.py --out bench/results/render.json
	$(BIN)/python -m bench.ssm --n 50 --out bench/results/ssm.json
	$(BIN)/python bench/highlight.py
	$(BIN)/python bench/recon.py --out bench/results/recon.json
	$(BIN)/python -m bench.sss_noise --out bench/results/sss_noise.json

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .hypothesis
