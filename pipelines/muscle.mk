# The muscle pipeline (the paper's anconeus case study, sections 5-6).
# Stages are file targets; variables select tools, options and data.
MUSCLE_OUT := $(OUT)/muscle

muscle: build
	@mkdir -p $(MUSCLE_OUT)
	@echo "muscle pipeline: $(MUSCLE_OUT)"

# --- pyramid ---
# Multiresolution hierarchy of the segmented muscle (paper Table 1). The fixed
# (bottom) and loaded (top) node sets use vx-pyramid's defaults: the nodes
# within 0.6 mm of each end of the muscle along its long axis.
MUSCLE_LEVELS ?= 1,2,4,8,16
MUSCLE_PYRAMID_OPTS ?=
$(MUSCLE_OUT)/hierarchy.h5: $(MUSCLE_OUT)/labels.h5 $(BIN)/vx-pyramid
	$(BIN)/vx-pyramid $< -o $@ --levels $(MUSCLE_LEVELS) $(MUSCLE_PYRAMID_OPTS)
	$(BIN)/vx-info $@

muscle: $(MUSCLE_OUT)/hierarchy.h5
# --- end pyramid ---

# --- segment ---
# vx-phantom writes the MRI-like slice stack (0.33 x 0.33 x 1 mm, 140x220x71)
# and its ground truth; phantom.txt (dims, spacing, seed voxel) is the stamp.
MUSCLE_NOISE ?= 0.03
MUSCLE_PHANTOM_SEED ?= 1
MUSCLE_SPACING := 0.00033,0.00033,0.001
MUSCLE_SLICES := $(MUSCLE_OUT)/slices
MUSCLE_TRUTH := $(MUSCLE_OUT)/truth.h5
MUSCLE_LABELS := $(MUSCLE_OUT)/labels.h5

$(MUSCLE_OUT)/phantom.txt: $(BIN)/vx-phantom
	@mkdir -p $(MUSCLE_OUT)
	$(BIN)/vx-phantom muscle -o $(MUSCLE_SLICES) --truth $(MUSCLE_TRUTH) \
	  --noise $(MUSCLE_NOISE) --seed $(MUSCLE_PHANTOM_SEED) > $@.tmp && mv $@.tmp $@

$(MUSCLE_LABELS): $(MUSCLE_OUT)/phantom.txt $(BIN)/vx-segment
	$(BIN)/vx-segment $(MUSCLE_SLICES) -o $@ --spacing $(MUSCLE_SPACING) \
	  --seed $$(awk '/^seed /{print $$2}' $(MUSCLE_OUT)/phantom.txt)

# --- fem ---
# Assemble K, M per level (default material: relaxed skeletal muscle), then
# the lowest vibration modes. The static-load demo (vx-simulate --method
# static) belongs to the dynamics block.
FEM_LEVELS ?= 1 2 4 8 16
FEM_MODES ?= 20
FEM_MODES_LEVELS ?= 2 4 8 16
FEM_ASSEMBLE_OPTS ?=
FEM_MODES_OPTS ?=

$(MUSCLE_OUT)/system_%.h5: $(MUSCLE_OUT)/hierarchy.h5 $(BIN)/vx-assemble
	$(BIN)/vx-assemble $< --level $* -o $@ $(FEM_ASSEMBLE_OPTS)

$(MUSCLE_OUT)/modes_%.h5: $(MUSCLE_OUT)/system_%.h5 $(BIN)/vx-modes
	$(BIN)/vx-modes $< --modes $(FEM_MODES) -o $@ $(FEM_MODES_OPTS)

# Benchmark (make bench): one JSON line per level, coarse to fine (assembly,
# nnz(K), ordering/symbolic/numeric factorization, nnz(L), one solve, 20
# modes, peak RSS so far in the process).
$(MUSCLE_OUT)/bench_fem.jsonl: $(foreach s,16 8 4 2 1,$(MUSCLE_OUT)/system_$(s).h5)
	$(CARGO) run --$(PROFILE) -q -p voxsim --example fem_bench -- $^ --modes 20 > $@.tmp && mv $@.tmp $@

.PHONY: muscle-fem
muscle-fem: $(foreach s,$(FEM_LEVELS),$(MUSCLE_OUT)/system_$(s).h5) \
            $(foreach s,$(FEM_MODES_LEVELS),$(MUSCLE_OUT)/modes_$(s).h5)
