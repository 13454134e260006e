# Benchmarks: bench/results.json (machine-readable) and bench/REPORT.md.
bench: build
	@mkdir -p bench
