# The chair pipeline (the paper's falling voxelized chair, section 4).
CHAIR_OUT := $(OUT)/chair

chair: build
	@mkdir -p $(CHAIR_OUT)
	@echo "chair pipeline: $(CHAIR_OUT)"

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
