# Benchmarks: bench/results.json (machine-readable) and bench/REPORT.md.
# Stage tools on the full-size phantoms plus the library benchmark programs
# (lib/examples), medians of BENCH_RUNS runs. BENCH_OPTS=--quick skips level 1;
# --no-mri skips the segmentation of real MRI volumes (pipelines/bench_mri.py).
BENCH_RUNS ?= 3
BENCH_OPTS ?=
EXAMPLES := $(CURDIR)/target/$(if $(filter dev,$(PROFILE)),debug,$(PROFILE))/examples

# Peers of the FEM solvers (pipelines/bench_peers.py: CHOLMOD + eigsh,
# pyamg + cg/lobpcg) in the bench's own venv, never needed by the tests.
# scikit-sparse 0.4.16 is the last release that builds against Debian 12's
# SuiteSparse 5; CHOLMOD runs on OpenBLAS (reference BLAS is 10x slower).
# nibabel (with scipy) prepares the MRI volumes of pipelines/bench_mri.py.
# The venv is brought up to date when this file changes (pip skips what is
# already installed).
BENCH_VENV ?= target/bench-venv
BENCH_DEB_PACKAGES := libsuitesparse-dev libopenblas-dev python3-venv
$(BENCH_VENV)/.ok: pipelines/bench.mk
	@missing=""; for p in $(BENCH_DEB_PACKAGES); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; fi
	python3 -m venv $(BENCH_VENV)
	$(BENCH_VENV)/bin/pip install -q numpy scipy pyamg h5py nibabel "scikit-sparse==0.4.16"
	@touch $@

bench: build $(BENCH_VENV)/.ok
	$(CARGO) build --profile $(PROFILE) -p voxsim --examples
	@mkdir -p bench
	python3 pipelines/bench.py --bin $(BIN) --examples $(EXAMPLES) --out bench --runs $(BENCH_RUNS) --peers-python $(BENCH_VENV)/bin/python $(BENCH_OPTS)

# --- pyramid ---
# vx-pyramid on the full muscle phantom to 5 levels, 2 threads: median of 5 runs.
.PHONY: bench-pyramid
bench-pyramid: $(MUSCLE_LABELS) build
	@mkdir -p bench
	@for i in 1 2 3 4 5; do \
	  s=$$(date +%s%N); $(BIN)/vx-pyramid -q --threads 2 $< -o bench/pyramid.h5 || exit 1; \
	  e=$$(date +%s%N); echo $$(( (e - s) / 1000000 )); done \
	| sort -n | sed -n 3p | awk '{ printf "vx-pyramid muscle 5 levels (2 threads): median %.3f s\n", $$1 / 1000 }' \
	| tee bench/pyramid.txt
	@rm -f bench/pyramid.h5 bench/pyramid.xmf
# --- end pyramid ---
