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

# --- voxelize ---
# The chair mesh (closed boxes, metres) voxelized at the default resolution
# 21 (one voxel per 4.5 cm design unit: 924 lattice nodes).
CHAIR_RESOLUTION ?= 21
CHAIR_OBJ := $(CHAIR_OUT)/chair.obj
CHAIR_LABELS := $(CHAIR_OUT)/labels.h5

$(CHAIR_OBJ): $(BIN)/vx-phantom
	@mkdir -p $(CHAIR_OUT)
	$(BIN)/vx-phantom chair -o $@

$(CHAIR_LABELS): $(CHAIR_OBJ) $(BIN)/vx-voxelize
	$(BIN)/vx-voxelize $< -o $@ --resolution $(CHAIR_RESOLUTION)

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
# --- render ---
# The falling chair as the paper shows it: wireframe lattice (Fig. 2) and
# curvilinear ray casting coloured by stress density (Fig. 3), with a ground
# plane and shadow. Input variable names may be adapted by the lead.
CHAIR_HIERARCHY ?= $(CHAIR_OUT)/hierarchy.h5
CHAIR_RENDER_TRAJ ?= $(CHAIR_OUT)/trajectory.h5
CHAIR_RENDER := $(CHAIR_OUT)/render

$(CHAIR_RENDER)/wireframe.gif: $(CHAIR_HIERARCHY) $(CHAIR_RENDER_TRAJ) $(BIN)/vx-render
	@mkdir -p $(CHAIR_RENDER)
	$(BIN)/vx-render $(CHAIR_HIERARCHY) $(CHAIR_RENDER_TRAJ) --mode wireframe --ground \
	  --range global --size 512x512 -o $(CHAIR_RENDER)/wireframe --animation $@
$(CHAIR_RENDER)/volume.gif: $(CHAIR_HIERARCHY) $(CHAIR_RENDER_TRAJ) $(BIN)/vx-render
	@mkdir -p $(CHAIR_RENDER)
	$(BIN)/vx-render $(CHAIR_HIERARCHY) $(CHAIR_RENDER_TRAJ) --mode volume --shadow \
	  --range global --size 512x512 -o $(CHAIR_RENDER)/volume --animation $@
$(CHAIR_RENDER)/energies.png: $(CHAIR_RENDER_TRAJ) $(BIN)/vx-plot
	@mkdir -p $(CHAIR_RENDER)
	$(BIN)/vx-plot energies $(CHAIR_RENDER_TRAJ) -o $@

chair-render: $(CHAIR_RENDER)/wireframe.gif $(CHAIR_RENDER)/volume.gif $(CHAIR_RENDER)/energies.png
.PHONY: chair-render
# --- end render ---
