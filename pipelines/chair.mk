# The chair pipeline (the paper's falling voxelized chair, section 4).
CHAIR_OUT := $(OUT)/chair

chair: build
	@mkdir -p $(CHAIR_OUT)
	@echo "chair pipeline: $(CHAIR_OUT)"

# --- pyramid ---
# The chair falls freely: one level (the spring lattice), no fixed or loaded nodes.
CHAIR_LEVELS ?= 1
$(CHAIR_OUT)/hierarchy.h5: $(CHAIR_OUT)/labels.h5 $(BIN)/vx-pyramid
	$(BIN)/vx-pyramid $< -o $@ --levels $(CHAIR_LEVELS) --fixed none --loaded none

chair: $(CHAIR_OUT)/hierarchy.h5
# --- end pyramid ---
