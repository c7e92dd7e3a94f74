# imap-jax. Every target builds .venv from the pinned requirements when it is missing or stale.
#   make train ENV=halfcheetah            train IMAP on sparse rewards with built-in defaults
#   make test                             the test suite
#   make eval RUN=runs/<dir> VIDEO=cheetah.gif   scores and a video of the deterministic policy
# Command-line variables (ENV=..., ALGO=..., SEEDS=..., any Config field) are passed on to the
# CLI as KEY=value overrides.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp
export XLA_PYTHON_CLIENT_PREALLOCATE ?= false
OVERRIDES := $(MAKEOVERRIDES)

.PHONY: venv test test-long test-ray train sweep eval bench-envs bench-combat bench-train exp-mamujoco exp-combat exp-ablation exp-judges clean

venv: $(STAMP)

$(STAMP): requirements/lock.txt requirements/nodeps.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements/lock.txt
	$(PY) -m pip install --quiet --no-deps -r requirements/nodeps.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# two xdist workers, one file each at a time; the 25 slowest tests listed at the end (tests/conftest.py
# shares one XLA compilation cache between the workers and every subprocess)
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=25 -m "not ray_cluster and not long" tests

# what make test leaves out to stay within ~15 min: the end-to-end checks of 30 s to 2 min each (every MJX
# one step against mamujoco_v1, two processes / two devices equal one, ...; the `long` marker in
# pyproject.toml lists them), known failures (strict xfails) and the jax-pin hang guard
test-long: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m long tests

# the real local-Ray test of experiments.run CLUSTER=ray (starts and stops its own Ray head); .ci/run runs it
test-ray: $(STAMP)
	$(PY) -m pytest -q -m ray_cluster tests/experiments/test_ray_fanout.py

train: $(STAMP)
	$(PY) -m imap_jax train $(OVERRIDES)

sweep: $(STAMP)
	$(PY) -m imap_jax sweep $(OVERRIDES)

eval: $(STAMP)
	$(PY) -m imap_jax eval $(OVERRIDES)

# experiments/run.py: one command per paper table; BUDGET=reduced (default) or BUDGET=full
exp-mamujoco exp-combat exp-ablation exp-judges: $(STAMP)
	$(PY) -m experiments.run $(patsubst exp-%,%,$@) $(OVERRIDES)

bench-envs: $(STAMP)
	$(PY) benchmarks/bench_envs.py $(OVERRIDES)

# Combat grid: speed beside JaxMARL's SMAX (in its own venv, requirements/bench.txt), and a
# rendered episode: make render-combat SCENARIO=zerg_5_vs_5 OUT=zerg.gif
BENCH_VENV := .venv-bench
BENCH_STAMP := $(BENCH_VENV)/.stamp
.PHONY: render-combat bench-jaxmarl

$(BENCH_STAMP): requirements/bench.txt
	test -x $(BENCH_VENV)/bin/python || $(PYTHON) -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/python -m pip install --quiet -r requirements/bench.txt
	touch $(BENCH_STAMP)

bench-combat: $(STAMP) $(BENCH_STAMP)
	$(PY) benchmarks/bench_combat.py $(filter-out SCENARIO=% OUT=%,$(OVERRIDES))

render-combat: $(STAMP)
	$(PY) -m envs.combat.render $(or $(SCENARIO),protoss_5_vs_5) $(or $(OUT),combat.gif)

# JaxMARL's own MAPPO (SMAX script) and IPPO (MABrax script) training functions on our envs via
# envs.adapters.jaxmarl, in the benchmark venv; the scripts come from a JaxMARL checkout:
#   make bench-jaxmarl JAXMARL_BASELINES=/path/to/JaxMARL/baselines [UPDATES=3 ...]
bench-jaxmarl: $(BENCH_STAMP)
	$(BENCH_VENV)/bin/python benchmarks/jaxmarl_adapter_check.py $(filter-out JAXMARL_BASELINES=%,$(OVERRIDES)) $(if $(JAXMARL_BASELINES),BASELINES=$(JAXMARL_BASELINES))

bench-train: $(STAMP)
	$(PY) benchmarks/bench_train.py $(OVERRIDES)

clean:
	rm -rf $(VENV) .pytest_cache
