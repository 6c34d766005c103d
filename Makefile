# Two commands on a fresh clone: `make demo` (the main job) and `make test` (the test suite).
# Both create a virtual environment in .venv and install the project into it first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

ZOO := hcdrnn drnn hcdrnn_paper mlp gru hcdrnn_n27 hcdrnn_n43 hcdrnn_hp10 drnn_hp10 mlp_hp10 gru_hp10

.PHONY: setup demo test test-fast bench checkpoints clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch is pinned to the CPU wheel (torch==2.13.0) in pyproject.toml.
	$(BIN)/python -m pip install --quiet -e '.[test,bench,ray]'
	@echo "compiling the NMPC's QP kernel (numba; once per install, cached)"
	$(BIN)/python -c "from hcdrnn.control import qp_kernel; qp_kernel.warm_up()"
	touch $(STAMP)

setup: $(STAMP)

# The main job: generate the default dataset (deterministic, seed 0), then evaluate the shipped
# checkpoints on it: the paper's prediction Tables 1, 2, 5 and Figure 5, then every controller on the
# closed-loop experiments (Tables 3, 4, 6, Figures 6-13), all in results/ and results/REPORT.md.
demo: data/stewart.h5
	$(BIN)/python -m hcdrnn.data info data/stewart.h5
	$(BIN)/python evaluate.py --checkpoints checkpoints --data data/stewart.h5 --out results

# The whole suite (what CI runs); test-fast leaves out the tests marked slow.
test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# The CPU kernels the dataset is computed with are pinned (ATen's vector code, MKL's code path): by
# default both follow the instruction set of the machine. The pins do not make an Intel and an AMD
# machine agree: each generates its own last bits (another fingerprint; docs/reliability.md).
REPRODUCIBLE := ATEN_CPU_CAPABILITY=avx2 MKL_CBWR=AVX2

data/stewart.h5: $(STAMP)
	$(REPRODUCIBLE) $(BIN)/python -m hcdrnn.data generate --out data/stewart.h5

# Retrain the shipped model zoo (configs/<name>.toml -> checkpoints/<name>/, TensorBoard in runs/<name>).
checkpoints: data/stewart.h5
	for m in $(ZOO); do \
		$(BIN)/python train.py --data data/stewart.h5 --config configs/$$m.toml --out checkpoints/$$m --logdir runs/$$m || exit 1; \
	done

bench: $(STAMP)
	$(BIN)/python bench/bench_plant.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis *.egg-info
