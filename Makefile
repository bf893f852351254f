# tcdiag — the two commands of the quick start are `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench fixtures clean install lint mutate

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[test,dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check tcdiag tests benchmarks

demo: $(STAMP)
	$(BIN)/tcdiag demo --out demo-output

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/decode_throughput.py
	$(BIN)/python benchmarks/converter_throughput.py
	$(BIN)/python benchmarks/analyze_throughput.py
	$(BIN)/python benchmarks/cli_throughput.py
	$(BIN)/python benchmarks/fleet_throughput.py
	$(BIN)/python benchmarks/gap_throughput.py

# planted bugs (tools/mutants.toml) against the tests that should catch them; minutes, not part of `test`
mutate: $(STAMP)
	$(BIN)/python tools/mutate.py

fixtures: $(STAMP)
	$(BIN)/python -m tcdiag.fixtures fixtures/candumps

clean:
	rm -rf $(VENV) demo-output build *.egg-info
