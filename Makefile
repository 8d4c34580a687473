# Two commands do all set-up on a fresh machine with Python 3.11:
#   make demo   the main job: a simulated stiffness trial through the ROS graph, then its analysis
#   make test   the test suite
# Both create .venv on first use.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# Every process that imports rclpy stays on this machine (no multicast out of it).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_LOG_DIR := $(CURDIR)/.ros_log
# Small matrices: BLAS threads only add noise.
export OMP_NUM_THREADS := 1
export OPENBLAS_NUM_THREADS := 1

PACKAGES := iiwa_common iiwa_ik_node sim_bridge stiffness_node

.PHONY: demo test test-fast lint config bench bench-all bench-peers venv clean

venv: $(STAMP)

$(STAMP): requirements.txt $(foreach p,$(PACKAGES),$(p)/setup.py $(p)/setup.cfg)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip<26.3"
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation $(foreach p,$(PACKAGES),-e ./$(p))
	touch $@

test: lint
	$(PY) -m pytest

# the unit layer alone (tests/unit: no rclpy, no processes of the graph), in about a minute
test-fast: $(STAMP)
	$(PY) -m pytest -m unit

# rewrite every config/*.yaml from the nodes' config classes (a unit test checks they agree)
config: $(STAMP)
	$(PY) -m iiwa_common.parameters --write

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

demo: $(STAMP)
	$(VENV)/bin/stiffness_experiment $(DEMO_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/ik_bench.py

# every benchmark (several minutes); results are recorded in benchmarks/README.md
bench-all: bench
	$(PY) benchmarks/stiffness_accuracy.py
	$(PY) benchmarks/sim_bench.py
	$(PY) benchmarks/loop_bench.py
	$(PY) benchmarks/ik_node_bench.py

# optional peers (roboticstoolbox-python, TRAC-IK) for the IK benchmark
bench-peers: $(STAMP)
	$(PY) -m pip install --quiet -r requirements-bench.txt

clean:
	rm -rf $(VENV) .ros_log build install log .pytest_cache
