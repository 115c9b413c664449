# One-command setup: every target below depends on `setup`, which builds .venv once and
# reinstalls only when pyproject.toml changes (the stamp file).
SHELL := /bin/bash
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python
export OMP_NUM_THREADS ?= 1
export MUJOCO_GL ?= egl

# A Python 3.12 that really runs (a pyenv shim can exist and still refuse): python3.12 on
# PATH, else pyenv's newest 3.12, else python3 if it is a 3.12.
PYTHON312 ?= $(shell \
	for c in "$$(command -v python3.12)" \
		$$(command -v pyenv >/dev/null 2>&1 && pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$$' | sort -rV | sed "s|^|$$(pyenv root)/versions/|; s|$$|/bin/python|") \
		"$$(command -v python3)"; do \
		[ -n "$$c" ] && "$$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null && echo "$$c" && break; \
	done)

.PHONY: setup test test-slow demo demo-iqt bench bench-dagger clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@if [ -z "$(PYTHON312)" ]; then echo "error: no Python 3.12 found (PATH or pyenv); lerobot 0.6.1 needs 3.12" >&2; exit 1; fi
	@if [ ! -x $(PY) ] || ! $(PY) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))'; then \
		rm -rf $(VENV) && $(PYTHON312) -m venv $(VENV); fi
	$(PY) -m pip install --quiet --upgrade "pip>=24"
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# Lint and format checks first (ruff, configured in pyproject.toml), then the tests.
# pytest exits 5 when a selection collects no test: not a failure.
test: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q; rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

test-slow: setup
	$(PY) -m pytest -q -m slow; rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

# The main job on the embedded default (conformal_reach, scripted expert, local dataset, a
# rerun file). A second `make demo` starts a fresh run in the same place.
demo: setup
	rm -rf outputs/demo
	$(VENV)/bin/lerobot-conformal-dagger --output_dir=outputs/demo --viz=save

demo-iqt: setup
	$(PY) scripts/demo_iqt.py --output_dir outputs/demo_iqt

bench: setup
	$(PY) scripts/bench_iqt.py
	$(PY) scripts/bench_policy.py
	$(PY) scripts/bench_worlds.py
	$(PY) scripts/bench_viz.py

# The gate benchmark (hours on 2 cores; resumable: rerun to continue). Records in docs/benchmarks/.
bench-dagger: setup
	$(VENV)/bin/lerobot-conformal-bench --tier=full --output_dir=outputs/bench --records=docs/benchmarks/dagger_records.jsonl
	$(PY) scripts/bench_summary.py docs/benchmarks/dagger_records.jsonl --write-docs

clean:
	rm -rf $(VENV) outputs .pytest_cache
