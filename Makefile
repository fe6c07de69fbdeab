# The two set-up commands: `make demo` and `make test`. Each creates .venv,
# installs diffshade with its test extras and libllvm19 (for Mitsuba's llvm
# variants) where it is missing, then runs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LLVM   := $(VENV)/llvm-path

# Dr.Jit finds libLLVM by itself; naming it keeps it off the older system LLVM 15.
RUN = DRJIT_LIBLLVM_PATH="$${DRJIT_LIBLLVM_PATH:-$$(cat $(LLVM))}"

.PHONY: demo test setup bench notebooks clean

setup: $(STAMP) $(LLVM)

# pip byte-compiles what it installs, and diffshade's own sources are compiled here too:
# where PYTHONDONTWRITEBYTECODE is set (as on this project's machines) Python writes no .pyc of its
# own, and every process (each test worker, command-line run and notebook kernel) would
# compile JAX, Mitsuba and diffshade from source again (measured: `import jax` 3 to 7 s).
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -m compileall -q diffshade
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

$(LLVM): scripts/ensure_llvm.sh | $(STAMP)
	bash scripts/ensure_llvm.sh > $(LLVM).tmp && mv $(LLVM).tmp $(LLVM)

demo: setup
	$(RUN) $(PY) -m diffshade.cli demo --out out/demo

# Two pytest workers, whole files to each (module fixtures stay shared): most of the
# suite's time is single-threaded compilation, which two processes overlap. The files
# go out longest first (tests/conftest.py, LONGEST_FIRST), not in xdist's order.
TEST_WORKERS ?= 2

test: setup
	$(RUN) $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

# Every benchmark, one after another (their timings must not disturb each other), then
# the docs regenerated from the results and checked against the code they measured.
BENCHMARKS := shading_accuracy perf_shading raster_speed backend_speed mitsuba_spp fit_vs_mitsuba \
              fit_accuracy radiosity cold_start mitsuba_agreement film accuracy_on_request default_render raytrace \
              textures

bench: setup
	set -e; for b in $(BENCHMARKS); do echo "== benchmarks/$$b.py"; $(RUN) $(PY) benchmarks/$$b.py; done
	$(PY) benchmarks/report.py
	$(PY) benchmarks/report.py --check

# Every tutorial built and executed again (after a change to diffshade/ or a builder:
# tests/test_notebooks.py fails on a notebook whose sources changed since its run).
notebooks: setup
	set -e; for b in notebooks/make_*.py; do echo "== $$b"; $(RUN) $(PY) $$b; done

clean:
	rm -rf $(VENV) out
