# All set-up happens here, idempotently, on a fresh machine: `make test`, `make demo`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
# Passive OpenMP waiting: spin-waiting threads make 2-core CPU runs many times slower under any load.
export OMP_WAIT_POLICY ?= PASSIVE
# Huge pages for torch's large CPU tensors (hybridocc/__init__.py: far fewer page faults, same memory).
export THP_MEM_ALLOC_ENABLE ?= 1
STAMP   := $(VENV)/.installed
DEMO    ?= runs/demo
TABLES  ?= runs/tables

.PHONY: test demo install clean bench tables tables-iv tables-v tables-vi tables-decide tables-quick gpu-check

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Reinstall only when the project metadata changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q --disable-pip-version-check -e '.[test,cpu]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

# synth -> train preset demo (hybridocc/config/presets/demo.yaml) -> eval -> report; rerunning resumes.
demo: $(STAMP)
	$(BIN)/python -m hybridocc.demo --out $(DEMO)

# The paper's ablation tables IV-VI and the decide table on the synthetic benchmark (docs/usage.md: "The paper's
# tables"); resumable, finished runs of the same code are reused. `tables` = all four.
tables: $(STAMP)
	$(BIN)/python -m hybridocc ablate --table all --out $(TABLES)

tables-iv tables-v tables-vi tables-decide tables-quick: tables-%: $(STAMP)
	$(BIN)/python -m hybridocc ablate --table $* --out $(TABLES)

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

# On a CUDA machine: its own venv with .[cuda,test], the suite, spconv vs torch training, bench_model fp32 / bf16,
# one paper-scale step -> benchmarks/results/gpu_check.json, within 10 minutes. Elsewhere: one line, exit 0.
gpu-check:
	$(PY) benchmarks/gpu_check.py

clean:
	rm -rf $(VENV) runs .pytest_cache
