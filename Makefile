# elirl_ros: two commands.
#   make demo   set up (first time: a few minutes) and run the demo
#   make test   set up and run the whole test suite
# Set-up is idempotent and keyed on hashes of the pins and message sources
# (tools/setup.sh); with nothing changed it takes seconds.
#
#   make test PYTEST_ARGS="-k roundtrip"      one test / a selection
#   make test PYTEST_ARGS="test/test_toolchain_dds.py -x"
#   make setup FORCE=1                        rebuild .venv and install/ from scratch
#   source tools/env.sh                       use the environment in your shell

SHELL := /bin/bash
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
ENV := source $(ROOT)/tools/env.sh &&
PY := python
PYTEST_ARGS ?=
PYTEST_TIMEOUT ?= 900

.PHONY: all setup demo test lint lock clean distclean

all: test

setup:
	@bash $(ROOT)/tools/setup.sh

test: setup
	@cd $(ROOT) && $(ENV) $(PY) -m pytest --timeout=$(PYTEST_TIMEOUT) $(PYTEST_ARGS)

# The main job: live learner + replay + queries + EVD table + PNG (elirl_ros/demo.py).
demo: setup
	@cd $(ROOT) && $(ENV) $(PY) -m elirl_ros.demo $(DEMO_ARGS)

lint: setup
	@cd $(ROOT) && $(ENV) $(PY) -m flake8 elirl_ros test tools benchmarks launch setup.py

# Regenerate constraints.txt (full pin set) from a fresh resolve of requirements.txt.
lock:
	@bash $(ROOT)/tools/lock.sh

clean:
	rm -rf $(ROOT)/build $(ROOT)/install $(ROOT)/log

distclean: clean
	rm -rf $(ROOT)/.venv
