# imap-jax. Every target builds .venv from the pinned requirements when it is missing or stale.
#   make train ENV=halfcheetah            train IMAP on sparse rewards with built-in defaults
#   make test                             the test suite
# Command-line variables (ENV=..., ALGO=..., SEEDS=..., any Config field) are passed on to the
# CLI as KEY=value overrides.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp
export XLA_PYTHON_CLIENT_PREALLOCATE ?= false
OVERRIDES := $(MAKEOVERRIDES)

.PHONY: venv test test-fast train sweep eval bench-envs bench-combat bench-train clean

venv: $(STAMP)

$(STAMP): requirements/lock.txt requirements/nodeps.txt pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements/lock.txt
	$(PY) -m pip install --quiet --no-deps -r requirements/nodeps.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

train: $(STAMP)
	$(PY) -m imap_jax train $(OVERRIDES)

sweep: $(STAMP)
	$(PY) -m imap_jax sweep $(OVERRIDES)

eval: $(STAMP)
	$(PY) -m imap_jax eval $(OVERRIDES)

bench-envs: $(STAMP)
	$(PY) benchmarks/bench_envs.py $(OVERRIDES)

bench-train: $(STAMP)
	$(PY) benchmarks/bench_train.py $(OVERRIDES)

clean:
	rm -rf $(VENV) .pytest_cache
