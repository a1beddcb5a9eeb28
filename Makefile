# mstrack: set-up, lint, tests and the demo.
#
#   make .venv      create/refresh the virtual environment (third-party requirements + the
#                   three mstrack packages, installed non-editable so that their data_files
#                   and ament index markers land in .venv/share)
#   make lint       ruff over src and test
#   make test       lint, then the whole pytest suite
#   make demo       run the point-target scenario into runs/demo (replacing the run there),
#                   recording a bag (runs/demo/bag) and drawing snapshot.png, metrics.png
#                   and run.gif
#   make results    regenerate docs/RESULTS.md's figures and tables (sweeps, consistency)
#   make bench      throughput and memory figures into bench/results.json, and a table
#   make clean      remove build/ install/ log/ runs/ and the venv stamps (keeps .venv)
#   make distclean  clean, and remove .venv too
#
# With a sourced ROS 2 Jazzy install (ROS_DISTRO=jazzy in the environment) the venv is made
# with --system-site-packages so that the system rclpy and message packages are used, and
# requirements-ros.txt (the ROS 2 Jazzy wheels from PyPI) is not installed.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := test

PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
PIP_VERSION := 24.3.1

# Two stamps: one for the third-party requirements (slow, rarely changes) and one for the
# project's own packages (fast, redone whenever anything under src/ changes).
REQ_STAMP := $(VENV)/.requirements-stamp
STAMP := $(VENV)/.mstrack-stamp

PKG_DIRS := src/mstrack_msgs_py src/mstrack_node src/mstrack_world
# Everything under src/ except what building or running leaves behind there.
SRC_FILES := $(shell find src -type f \
	-not -path '*/__pycache__/*' -not -name '*.py[co]' \
	-not -path 'src/*/build/*' -not -path '*.egg-info/*' 2>/dev/null)

ifeq ($(ROS_DISTRO),jazzy)
VENV_FLAGS := --system-site-packages
REQ_FILES := requirements.txt
else
VENV_FLAGS :=
REQ_FILES := requirements-ros.txt requirements.txt
endif

# ROS_DOMAIN_ID for a test run: the caller's if set, else test/conftest.py picks one in
# 1..100 that no DDS participant on this machine is using (mstrack_world.domains), so two
# concurrent runs never hear each other. Discovery stays on this machine.
TEST_ENV := ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
PYTEST_FLAGS := -q -p no:cacheprovider --timeout=600 --timeout-method=thread

.PHONY: .venv lint test demo results bench clean distclean

.venv: $(STAMP)

$(REQ_STAMP): requirements.txt requirements-ros.txt
ifneq ($(filter-out jazzy,$(ROS_DISTRO)),)
	@echo "warning: ROS_DISTRO=$(ROS_DISTRO) is not jazzy; installing the ROS 2 Jazzy wheels" >&2
endif
	test -x $(VPY) || $(PYTHON) -m venv $(VENV_FLAGS) $(VENV)
	$(VPY) -m pip install --quiet --upgrade pip==$(PIP_VERSION)
	$(VPY) -m pip install --quiet $(addprefix -r ,$(REQ_FILES))
	touch $@

# --no-build-isolation: build with the venv's pinned setuptools, offline and fast.
# setuptools builds in the source tree (src/<pkg>/build, *.egg-info); those are removed
# before and after so that a module deleted from src/ cannot linger in the next install.
$(STAMP): $(REQ_STAMP) $(SRC_FILES)
	rm -rf $(addsuffix /build,$(PKG_DIRS)) $(addsuffix /*.egg-info,$(PKG_DIRS))
	$(VPY) -m pip install --quiet --no-deps --force-reinstall --no-build-isolation $(PKG_DIRS)
	rm -rf $(addsuffix /build,$(PKG_DIRS)) $(addsuffix /*.egg-info,$(PKG_DIRS))
	touch $@

lint: $(STAMP)
	$(VENV)/bin/ruff check src test

test: lint
	$(TEST_ENV) $(VPY) -m pytest test $(PYTEST_FLAGS)

demo: $(STAMP)
	rm -rf runs/demo/bag  # the demo's own previous bag: mstrack never overwrites a bag
	$(VENV)/bin/mstrack run config/point_target.yaml --out runs/demo --overwrite --bag
	$(VENV)/bin/mstrack report runs/demo

# ROS experiments of the bench use domains 141..160 unless the caller chose one.
BENCH_DOMAIN := $(shell echo $$(( 141 + $$PPID % 20 )))

results: $(STAMP)
	@start=$$(date +%s); \
	$(VPY) -m mstrack_world.results --config config/point_target.yaml --seeds $${SEEDS:-20} \
		--docs docs; \
	echo "make results: took $$(( $$(date +%s) - start )) s"

bench: $(STAMP)
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-$(BENCH_DOMAIN)} \
		$(VPY) -m mstrack_world.bench --out bench/results.json

clean:
	rm -rf build install log runs $(REQ_STAMP) $(STAMP)
	rm -rf $(addsuffix /build,$(PKG_DIRS)) $(addsuffix /*.egg-info,$(PKG_DIRS))

distclean: clean
	rm -rf $(VENV)
