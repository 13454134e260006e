# The chair pipeline (the paper's falling voxelized chair, section 4).
CHAIR_OUT := $(OUT)/chair

chair: build
	@mkdir -p $(CHAIR_OUT)
	@echo "chair pipeline: $(CHAIR_OUT)"

# --- springs ---
# Mass-spring lattice of one level of the chair hierarchy, then the drop:
# the lattice falls from CHAIR_HEIGHT, tilted, bounces and settles (936 frames).
CHAIR_SPRING_LEVEL ?= 1
CHAIR_SPRING_FLAGS ?= --spring-youngs 2e5 --spring-density 600 --spring-damping 1
CHAIR_SIM_FLAGS ?= --scheme euler --height 0.3 --tilt 1,1,0,20 --spin 0,2,0 --restitution 0.5 --friction 0.5

$(CHAIR_OUT)/chair-springs.h5: $(CHAIR_OUT)/hierarchy.h5 $(BIN)/vx-assemble
	$(BIN)/vx-assemble $< -o $@ --level $(CHAIR_SPRING_LEVEL) --model springs $(CHAIR_SPRING_FLAGS)

$(CHAIR_OUT)/chair-trajectory.h5: $(CHAIR_OUT)/chair-springs.h5 $(BIN)/vx-simulate
	$(BIN)/vx-simulate $< -o $@ $(CHAIR_SIM_FLAGS)

chair: $(CHAIR_OUT)/chair-trajectory.h5
