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
