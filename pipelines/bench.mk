# Benchmarks: bench/results.json (machine-readable) and bench/REPORT.md.
# Stage tools on the full-size phantoms plus the library benchmark programs
# (lib/examples), medians of BENCH_RUNS runs. BENCH_OPTS=--quick skips level 1.
BENCH_RUNS ?= 3
BENCH_OPTS ?=
EXAMPLES := $(CURDIR)/target/$(if $(filter dev,$(PROFILE)),debug,$(PROFILE))/examples

bench: build
	$(CARGO) build --profile $(PROFILE) -p voxsim --examples
	@mkdir -p bench
	python3 pipelines/bench.py --bin $(BIN) --examples $(EXAMPLES) --out bench --runs $(BENCH_RUNS) $(BENCH_OPTS)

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
