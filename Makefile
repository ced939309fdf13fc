# elirl_ros: two commands.
#   make demo   set up (first time: a few minutes) and run the demo
#   make test   set up and run the whole test suite
#   make test-fast   the ROS-free tests that are not slow (the inner loop, < 3 min)
#   make docs   the documentation site (docs/) into build/docs
# Set-up is idempotent and keyed on hashes of the pins and message sources
# (tools/setup.sh); with nothing changed it takes seconds.
#
#   make test PYTEST_ARGS="-k roundtrip"      one test / a selection
#   make test PYTEST_ARGS="test/test_toolchain_dds.py -x"
#   make soak                                 the ROS tests 20 times under CPU load
#   make soak SOAK_N=3 SOAK_ARGS="-m ros"     only the tests marked ros
#   make soak SOAK_N=3 SOAK_ARGS="test/test_node_learner.py"
#   make setup FORCE=1                        rebuild .venv and install/ from scratch
#   source tools/env.sh                       use the environment in your shell

SHELL := /bin/bash
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
ENV := source $(ROOT)/tools/env.sh &&
PY := python
PYTEST_ARGS ?=
PYTEST_TIMEOUT ?= 900

.PHONY: all setup demo test test-fast soak lint lock docs clean distclean

all: test

setup:
	@bash $(ROOT)/tools/setup.sh

test: setup
	@cd $(ROOT) && $(ENV) $(PY) -m pytest --timeout=$(PYTEST_TIMEOUT) $(PYTEST_ARGS)

# The inner loop: the ROS-free tests that are not slow (slow = marked in the code or
# measured at >= 1 s: test/slow_tests.txt, tools/slow_tests.py). Under 3 min on 2 cores.
FAST_MARKERS := not slow and not ros and not ros2cli
# ELIRL_TEST_FAST=1 also skips every test that asks for ROS (ros_helpers.require_ros).
test-fast: setup
	@cd $(ROOT) && $(ENV) ELIRL_TEST_FAST=1 $(PY) -m pytest --timeout=$(PYTEST_TIMEOUT) \
		-m "$(FAST_MARKERS)" $(PYTEST_ARGS)

# Flakiness check: SOAK_N runs (default 20) of the ROS tests (SOAK_ARGS, default: every
# module that starts ROS processes; the `ros` marker alone misses test_record_replay's
# and test_load's) in a row, with busy loops on every core (SOAK_LOAD, default nproc)
# started and stopped by tools/soak.sh; fails if any run fails (log/soak/run-<i>.log).
SOAK_N ?= 20
SOAK_ARGS ?= test/test_node_learner.py test/test_record_replay.py test/test_faults.py \
	test/test_rejections.py test/test_kb_guard.py test/test_toolchain_dds.py test/test_load.py \
	test/test_node_fitter.py test/test_ros2cli.py test/test_node_fleet_netns.py \
	test/test_crash_reports.py test/test_node_services.py test/test_shm_cleanup.py \
	test/test_rosbag2.py test/test_managed_learner.py test/test_node_actions.py
# SOAK_JOBS pytest-xdist workers per run (1: the modules one after another)
SOAK_JOBS ?= 3
soak: setup
	@SOAK_JOBS=$(SOAK_JOBS) bash $(ROOT)/tools/soak.sh $(SOAK_N) $(SOAK_ARGS)

# The main job: live learner + replay + queries + EVD table + PNG (elirl_ros/demo.py).
demo: setup
	@cd $(ROOT) && $(ENV) $(PY) -m elirl_ros.demo $(DEMO_ARGS)

# The documentation site (docs/: Sphinx + myst-parser, the API reference from the
# docstrings) into build/docs; open build/docs/index.html. Warnings are errors, as in
# test/test_docs.py.
docs: setup
	@cd $(ROOT) && $(ENV) $(PY) -m sphinx -W --keep-going -q -b html docs build/docs
	@echo "docs: $(ROOT)/build/docs/index.html"

lint: setup
	@cd $(ROOT) && $(ENV) $(PY) -m flake8 elirl_ros test tools benchmarks launch setup.py

# Regenerate constraints.txt (full pin set) from a fresh resolve of requirements.txt.
lock:
	@bash $(ROOT)/tools/lock.sh

clean:
	rm -rf $(ROOT)/build $(ROOT)/install $(ROOT)/log

distclean: clean
	rm -rf $(ROOT)/.venv
