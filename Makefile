# `make test` and `make run` create or refresh .venv from the pinned requirements, build the
# moveit_msgs subset (moveit_msgs_subset/, skipped where a real moveit_msgs exists) and the
# interface package into it, install mace_ros, then test or run. Stamps make a second call a no-op.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.stamp
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
# Domain IDs 1-100: on Linux, higher ones map to ports in the ephemeral range.
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 100 + 1 )))
export PYTHONDONTWRITEBYTECODE := 1

PACKAGE_FILES := $(shell find mace_ros config scripts -type f -not -name '*.pyc' -not -path '*/__pycache__/*' 2>/dev/null) setup.py setup.cfg package.xml resource/mace_ros
INTERFACE_FILES := $(shell find srv_defs -type f)
MOVEIT_MSGS_FILES := $(shell find moveit_msgs_subset -type f)

.PHONY: test test-unit test-node run bench venv clean

venv: $(STAMP).package

$(STAMP).deps: requirements.txt requirements-core.txt constraints.txt
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
	touch $@

$(STAMP).moveit_msgs: $(STAMP).deps $(MOVEIT_MSGS_FILES) tools/build_moveit_msgs.sh tools/ament_build.sh
	tools/build_moveit_msgs.sh $(VENV)
	touch $@

$(STAMP).interfaces: $(STAMP).moveit_msgs $(INTERFACE_FILES) tools/build_interfaces.sh tools/ament_build.sh
	tools/build_interfaces.sh $(VENV)
	touch $@

$(STAMP).package: $(STAMP).interfaces $(PACKAGE_FILES)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --force-reinstall .
	rm -rf build/lib build/bdist* *.egg-info
	# Compile the numba kernels once (cached on disk beside them): the installed copy and this checkout's.
	cd / && $(CURDIR)/$(VENV)/bin/python -c "import mace_ros.ik.kernel, mace_ros.prior.kernel"
	$(VENV)/bin/python -c "import mace_ros.ik.kernel, mace_ros.prior.kernel"
	touch $@

test: $(STAMP).package
	$(VENV)/bin/python -m pytest -q test

# One side of the suite (setup.cfg's markers): in-process tests, or those that start ik_server / ROS nodes.
test-unit: $(STAMP).package
	$(VENV)/bin/python -m pytest -q -m unit test

test-node: $(STAMP).package
	$(VENV)/bin/python -m pytest -q -m node test

run: $(STAMP).package
	$(VENV)/bin/ik_server --ros-args --params-file $(VENV)/share/mace_ros/config/ik_server.yaml

bench: $(STAMP).package
	$(VENV)/bin/mace-ros bench

clean:
	rm -rf $(VENV) build
