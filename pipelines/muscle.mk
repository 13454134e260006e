# The muscle pipeline (the paper's anconeus case study, sections 5-6).
# Stages are file targets; variables select tools, options and data.
MUSCLE_OUT := $(OUT)/muscle

muscle: build
	@mkdir -p $(MUSCLE_OUT)
	@echo "muscle pipeline: $(MUSCLE_OUT)"

# --- fem ---
# Assemble K, M per level (default material: relaxed skeletal muscle), then
# the lowest vibration modes. The static-load demo (vx-simulate --method
# static) belongs to the dynamics block.
FEM_LEVELS ?= 1 2 4 8 16
FEM_MODES ?= 20
FEM_MODES_LEVELS ?= 2 4 8 16
FEM_ASSEMBLE_OPTS ?=
FEM_MODES_OPTS ?=

$(MUSCLE_OUT)/system_%.h5: $(MUSCLE_OUT)/hierarchy.h5
	$(BIN)/vx-assemble $< --level $* -o $@ $(FEM_ASSEMBLE_OPTS)

$(MUSCLE_OUT)/modes_%.h5: $(MUSCLE_OUT)/system_%.h5
	$(BIN)/vx-modes $< --modes $(FEM_MODES) -o $@ $(FEM_MODES_OPTS)

.PHONY: muscle-fem
muscle-fem: $(foreach s,$(FEM_LEVELS),$(MUSCLE_OUT)/system_$(s).h5) \
            $(foreach s,$(FEM_MODES_LEVELS),$(MUSCLE_OUT)/modes_$(s).h5)
