# The two set-up commands: `make demo` and `make test`. Each creates .venv,
# installs diffshade with its test extras (and libllvm19 for Mitsuba's llvm
# variants where it is missing), then runs.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test setup llvm bench clean

setup: $(STAMP) llvm

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

# Mitsuba's llvm_ad_* variants abort on LLVM 15 ("Cannot select ... fminimum").
llvm:
	@bash scripts/ensure_llvm.sh

demo: setup
	$(PY) -m diffshade.cli demo --out out/demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/shading_accuracy.py

clean:
	rm -rf $(VENV) out
