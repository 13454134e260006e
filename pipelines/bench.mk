# Benchmarks: bench/results.json (machine-readable) and bench/REPORT.md.
bench: build
	@mkdir -p bench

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

bench: bench-pyramid
# --- end pyramid ---
