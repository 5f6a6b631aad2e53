# The user's entry points. Every target does its own set-up: the venv from the pinned
# constraints, then the images (cached by input hash, so a second run is quick).

SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
RUNE := $(VENV)/bin/rune
STAMP := $(VENV)/.installed
SCEN ?= scenario5
ALGO ?= 2
MODE ?= realtime
PYTEST_ARGS ?=

.PHONY: help venv images sdk vm-assets test test-unit lint down verify scenario scenarios lock clean \
        qomet-check bench-channel bench-shaper bench-planner bench-barrier bench-churn bench-view bench-export faults \
        reproduce

help:
	@echo "make scenario SCEN=scenario5 [ALGO=1|2] [MODE=realtime|fast]  run a thesis scenario"
	@echo "make scenarios     scenarios 1-5 x algorithms 1, 2 (fast), scenario 5 real time"
	@echo "make test          lint + every test tier (unit, kernel, containers), as CI runs it"
	@echo "make test-unit     the pure tests only (no Docker, no root)"
	@echo "make images        build rune-master, mapmanager, robot and the SDK's example robot (offline, cached)"
	@echo "make sdk           the SDK's wheel, dist/rune_space-VERSION-py3-none-any.whl (docs/sdk.md)"
	@echo "make down          remove every container, network and volume the testbed made"
	@echo "make verify        list what the testbed left on this machine (exit 1 if anything)"
	@echo "make bench-channel|bench-shaper|bench-planner|bench-barrier|bench-churn|bench-exit|bench-multihost|bench-view|bench-export|bench-scale|bench-master|bench-manet|bench-capture"
	@echo "make faults [SEED=1]  a seeded fault campaign over scenarios 3 and 4 (fast)"
	@echo "make reproduce [SEEDS=20] [REPRODUCE_ARGS=...]  chapter 7 over many seeds (docs/reproduction.md)"
	@echo "make qomet-check   reproduce QOMET's two reference outputs"
	@echo "make lock          re-resolve requirements/constraints.txt from PyPI"

venv: $(STAMP)

$(STAMP): pyproject.toml requirements/constraints.txt host/setup.sh
	bash host/setup.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c requirements/constraints.txt -e '.[dev,analysis,foxglove]'
	touch $@

images: $(STAMP)
	$(PY) images/build.py

# runespace alone, to write a space against (docs/sdk.md); no Docker
sdk: $(STAMP)
	$(PY) images/build.py sdk

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

# The netem test VM (this kernel has no sch_netem): qemu, a Debian kernel, an initramfs (cached).
vm-assets: $(STAMP)
	bash tests/vm/build.sh

# Ends with `rune down --verify`: whatever the tests did, nothing of the testbed may be left.
test: lint images vm-assets
	status=0; $(VENV)/bin/pytest $(PYTEST_ARGS) || status=$$?; \
	  $(RUNE) down --verify || status=1; exit $$status

test-unit: $(STAMP)
	$(VENV)/bin/pytest tests/unit $(PYTEST_ARGS)

down: $(STAMP)
	$(RUNE) down

verify: $(STAMP)
	$(RUNE) verify

scenario: images
	$(RUNE) run scenarios/$(SCEN) --algorithm $(ALGO) --mode $(MODE)

# Scenarios 1-5 with both algorithms in fast mode, then scenario 5 in real time (about 45 min).
scenarios: images
	$(PY) tests/bench/bench_scenarios.py

# How many robots one host keeps in real time: scenario 5, scenario6-150, scenario6-200, one
# after another (about 35 min); last line `scale: largest_realtime=N` (docs/performance.md).
# The per-receiver medium: 100 robots' hellos and scenario 5's traffic in real time (docs/manet.md).
# What a capture costs: scenario 5 in real time with ten robots captured on both taps
# (last line `capture: robots=100 captured=10 overrun_pct=... capture_cpu_ms_per_step=...`).
.PHONY: bench-capture
bench-capture: images
	$(PY) tests/bench/bench_capture.py

.PHONY: bench-manet
bench-manet: images
	$(PY) tests/bench/bench_manet.py

.PHONY: bench-scale
bench-scale: images
	$(PY) tests/bench/bench_scale.py

# The live view over scenario 5 in real time: bytes per step, drawing time, the README's picture.
bench-view: images
	$(PY) tests/bench/bench_view.py

# Scenario 5's results as MCAP (run in fast mode first unless EXPORT_RESULTS=DIR is given): last
# line `export: robots=100 steps=... mcap_bytes=... export_s=...`; the bar: under a tenth of the
# run's emulated time (docs/foxglove.md).
EXPORT_RESULTS ?=
.PHONY: bench-export
bench-export: images
	$(PY) tests/bench/bench_export.py $(if $(EXPORT_RESULTS),--results $(EXPORT_RESULTS))

# A seeded fault campaign: scenarios 3 and 4 in fast mode, every kind of fault (about 10 min).
SEED ?= 1
faults: images
	$(PY) tests/bench/bench_faults.py --seed $(SEED)

# Chapter 7 over many seeds: scenarios 3, 4 x planner thesis, project x algorithms 1, 2, fast
# mode, one run after another (resumes from results/reproduce/runs.jsonl); docs/reproduction.md
SEEDS ?= 20
REPRODUCE_ARGS ?=
reproduce: images
	$(RUNE) reproduce --seeds $(SEEDS) $(REPRODUCE_ARGS)

bench-channel: $(STAMP)
	$(PY) tests/bench/bench_channel.py

bench-shaper: images
	$(PY) tests/bench/bench_shaper.py

# OMPL and pyrvo are for comparison only: they live in a venv of their own, never in the images.
BENCH_VENV := .cache/bench-venv
$(BENCH_VENV)/.installed: pyproject.toml requirements/constraints.txt
	$(PYTHON) -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/pip install -q -c requirements/constraints.txt -e .
	$(BENCH_VENV)/bin/pip install -q ompl==1.7.0
	$(BENCH_VENV)/bin/pip install -q --no-deps pyrvo
	touch $@

bench-planner: $(BENCH_VENV)/.installed
	$(BENCH_VENV)/bin/python tests/bench/bench_planner.py

# Both QOMET reference outputs, reproduced byte for byte (QOMET's files, in tests/vectors).
QOMET_VECTORS ?= tests/vectors/qomet
qomet-check: $(STAMP)
	$(PY) -m channel qomet $(QOMET_VECTORS)/qomet-1.3.1_scenario.xml --compat qomet-1.3 \
	  | diff -q - $(QOMET_VECTORS)/qomet-1.3.1_scenario.xml.out
	$(PY) -m channel qomet $(QOMET_VECTORS)/qomet-2.1.0_scenario.xml --compat qomet-2.1 \
	  | diff -q - $(QOMET_VECTORS)/qomet-2.1.0_scenario.xml.out
	@echo "qomet-check: both reference outputs reproduced"

bench-barrier: $(STAMP)
	$(PY) tests/bench/bench_barrier.py --against-floor

# Scenario 5 on the host's engine, then across a local three-node swarm (tests/multihost), in
# real time: the swarm's overhead (last line `multihost: nodes=3 robots=100 ...`).
.PHONY: bench-multihost
bench-multihost: images
	$(PY) tests/bench/bench_multihost.py

# What one container's exit costs the engine on 0, 1 and 2 networks (the end of a run's floor:
# the spaces stop one at a time); one `exit: networks=... median_ms=...` line per count.
.PHONY: bench-exit
bench-exit: images
	$(PY) tests/bench/bench_exit.py

# Teardown churn: 30 bring-up/teardown cycles of a 2-robot experiment and 5 of scenario 4,
# counting the networks the engine left stuck (one `churn: {...}` line per scenario).
bench-churn: images
	$(VENV)/bin/pytest -s -p no:cacheprovider tests/integration/test_teardown_churn.py

# The Map Manager's collision check and visual sensor per step (scenario 5 and the office).
.PHONY: bench-world
bench-world: $(STAMP)
	$(PY) tests/bench/bench_world.py

# The master's step (ΔQ over the pairs in reach, the shaper's changes, the barrier's release to
# fake spaces) and the Map Manager's world, no containers, at 1,000 and 2,000 robots at
# scenario 5's density (lines `master: robots=... deltaq_ms_p95=... step_ms_p95=...`); then
# scenario7-500 on this host in fast mode (last line `master: scale500 fast steps_per_s=...`).
.PHONY: bench-master
bench-master: images
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(PY) tests/bench/bench_master.py --full --scale500

# Resolve the dependencies of pyproject.toml afresh and pin them (review the diff, then commit).
lock:
	rm -rf .cache/lock-venv && $(PYTHON) -m venv .cache/lock-venv
	.cache/lock-venv/bin/pip install -q '.[dev,analysis,foxglove]'
	{ echo "# Exact versions of every Python dependency (runtime and dev), for the host venv and the image wheelhouse."; \
	  echo "# Regenerate with 'make lock' (resolves pyproject.toml afresh from PyPI)."; \
	  .cache/lock-venv/bin/pip freeze --exclude rune-testbed | grep -v -i '^cython=='; } > requirements/constraints.txt

clean: down
	rm -rf .cache/wheelhouse .cache/build $(VENV)
