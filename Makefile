# mpisph: the two commands of the README.
#   make run    set up (apt + .venv) and run the default case on 2 ranks
#   make test   set up and run the whole test suite on 1, 2 and 3 ranks
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
NP ?= 2
CASE ?= runs/reversed_vortex.toml
OUT ?= out/$(basename $(notdir $(CASE)))
APT_PACKAGES := openmpi-bin python3-petsc4py python3-mpi4py python3-h5py-mpi python3-matplotlib python3-venv python3-pip python3-meshio python3-numba
# Open MPI refuses root and more ranks than cores unless told; harmless otherwise.
MPIRUN := OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1 mpirun
PYTEST := $(PY) -m pytest -q -p no:cacheprovider

.PHONY: setup kernels run figures test test-serial test-mpi2 test-mpi3 validate bench clean
setup: $(VENV)/.installed

$(VENV)/.apt-done: Makefile
	@if ! dpkg -s $(APT_PACKAGES) >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $(APT_PACKAGES); \
	fi
	@[ -d $(VENV) ] || /usr/bin/python3 -m venv --system-site-packages $(VENV)
	@touch $@

$(VENV)/.installed: $(VENV)/.apt-done pyproject.toml
	$(PY) -m pip install -q --disable-pip-version-check -e '.[test]'
	@touch $@

# numba compiles the pair kernels once per checkout (about 2 min on one core of the AMD
# kind, 2026-12-22) and caches them in mpisph/__pycache__; compiled here, before the
# tests, so that no test's process and no pair of them compiles them at the same time
# (1 s once cached)
kernels: setup
	$(PY) -c "from mpisph.integrator import warm_up_kernels; warm_up_kernels(2, True); warm_up_kernels(3, True)"

run: kernels
	$(MPIRUN) -n $(NP) $(PY) -m mpisph $(CASE) -o $(OUT) --overwrite
	$(PY) -m mpisph.plot $(OUT)

# the paper's Figs. 3-5: four variants of the reversed vortex (about 3 min at dx = 0.01 on 2 cores, measured 175 s)
figures: setup
	$(PY) runs/reversed_vortex_figures.py --ranks $(NP)

test: kernels test-serial test-mpi2 test-mpi3

# the one-rank suite: the tests that start no MPI job on both cores (pytest-xdist, a
# worker out of tests takes the other's pending ones), then those that start MPI jobs of
# their own (marked "launches" by tests/conftest.py), one at a time
TEST_WORKERS ?= 2
test-serial: kernels
	$(PYTEST) -n $(TEST_WORKERS) --dist worksteal -m "not launches and not validation" tests
	$(PYTEST) -m "launches and not validation" tests

# the long validation runs at finer resolutions that make test leaves out (marked validation)
validate: kernels
	$(PYTEST) -n $(TEST_WORKERS) --dist worksteal -m validation tests

test-mpi2: kernels
	$(MPIRUN) -n 2 $(PY) -m pytest -q -p no:cacheprovider -m "not serial" tests

test-mpi3: kernels
	$(MPIRUN) -n 3 $(PY) -m pytest -q -p no:cacheprovider -m "mpi3" tests

bench: setup
	$(PY) -m mpisph.bench

clean:
	rm -rf $(VENV) out
