# The chair pipeline: the paper's falling voxelized chair (section 4).
#
#   vx-phantom chair (OBJ) -> vx-voxelize -> vx-pyramid (one level)
#   -> vx-assemble --model springs -> vx-simulate (936 frames)
#   -> wireframe (Fig. 2) and ray-cast volume (Fig. 3) GIFs.
#
# Variables: MESH=file.obj|stl uses your own mesh; VOXELIZE=prog etc. replace
# a stage (as in muscle.mk).
CHAIR_OUT := $(OUT)/chair
# Stage settings files are written as they are read (Makefile: settings);
# this only tells make that they need no recipe.
$(CHAIR_OUT)/.settings/%: ;
CT = bash pipelines/timed.sh $(CHAIR_OUT)/timings.tsv
VOXELIZE ?= $(BIN)/vx-voxelize

# --- voxelize ---
# The chair mesh (closed boxes, metres) voxelized at resolution 21 (one voxel
# per 4.5 cm design unit: 924 lattice nodes; the paper's chair has 888).
CHAIR_RESOLUTION ?= 21
CHAIR_LABELS := $(CHAIR_OUT)/labels.h5
ifeq ($(MESH),)
CHAIR_OBJ := $(CHAIR_OUT)/chair.obj
$(CHAIR_OBJ): $$(call settings,$(CHAIR_OUT)/.settings/phantom,PHANTOM) | tools
	@mkdir -p $(CHAIR_OUT)
	$(CT) $(PHANTOM) chair -o $@
else
CHAIR_OBJ := $(MESH)
endif

$(CHAIR_LABELS): $(CHAIR_OBJ) $$(call settings,$(CHAIR_OUT)/.settings/voxelize,VOXELIZE CHAIR_RESOLUTION) | tools
	@mkdir -p $(CHAIR_OUT)
	$(CT) $(VOXELIZE) $< -o $@ --resolution $(CHAIR_RESOLUTION)

# --- pyramid ---
# The chair falls freely: one level (the spring lattice), no fixed or loaded nodes.
CHAIR_LEVEL ?= 1
CHAIR_HIERARCHY := $(CHAIR_OUT)/hierarchy.h5
$(CHAIR_HIERARCHY): $(CHAIR_LABELS) $$(call settings,$(CHAIR_OUT)/.settings/pyramid,PYRAMID CHAIR_LEVEL) | tools
	$(CT) $(PYRAMID) $< -o $@ --levels $(CHAIR_LEVEL) --fixed none --loaded none
	$(INFO) $@ > $(CHAIR_OUT)/hierarchy.txt

# --- springs ---
# Mass-spring lattice, then the drop: the lattice falls from the given height,
# tilted and spinning, bounces and settles (936 frames, as the paper's run).
CHAIR_SPRING_FLAGS ?= --spring-youngs 1e6 --spring-density 600 --spring-damping 2
CHAIR_SIM_FLAGS ?= --scheme euler --height 0.3 --tilt 1,1,0,20 --spin 0,2,0 --restitution 0.5 --friction 0.5
CHAIR_SPRINGS := $(CHAIR_OUT)/springs.h5
CHAIR_TRAJ := $(CHAIR_OUT)/trajectory.h5

$(CHAIR_SPRINGS): $(CHAIR_HIERARCHY) $$(call settings,$(CHAIR_OUT)/.settings/assemble,ASSEMBLE CHAIR_SPRING_FLAGS) | tools
	$(CT) $(ASSEMBLE) $< -o $@ --level $(CHAIR_LEVEL) --model springs $(CHAIR_SPRING_FLAGS)

$(CHAIR_TRAJ): $(CHAIR_SPRINGS) $$(call settings,$(CHAIR_OUT)/.settings/simulate,SIMULATE CHAIR_SIM_FLAGS) | tools
	$(CT) $(SIMULATE) $< -o $@ $(CHAIR_SIM_FLAGS)

# --- render ---
# Wireframe lattice (Fig. 2) and curvilinear ray casting coloured by stress
# density (Fig. 3), with a ground plane; every CHAIR_FRAME_STEP-th frame.
CHAIR_RENDER := $(CHAIR_OUT)/render
CHAIR_FRAME_STEP ?= 4
CHAIR_VOLUME_STEP ?= 12
# The chair's transfer function: a thin, weakly stressed lattice at the
# default opacity (0.25 a voxel, scaled by the stress index from --bias 64)
# is a faint smudge; every voxel half dense and nearly opaque shows the
# chair, stress still colouring it (tests/cli/render.rs checks 80 % of its
# silhouette).
CHAIR_VOLUME_OPTS ?= --opacity 0.9 --bias 128

$(CHAIR_RENDER)/wireframe.gif: $(CHAIR_HIERARCHY) $(CHAIR_TRAJ) $$(call settings,$(CHAIR_OUT)/.settings/wireframe,RENDER CHAIR_FRAME_STEP) | tools
	@mkdir -p $(CHAIR_RENDER)
	$(CT) $(RENDER) $< $(word 2,$^) --level $(CHAIR_LEVEL) --mode wireframe --ground \
	  --frames 0-935:$(CHAIR_FRAME_STEP) --size 384x384 -o $(CHAIR_RENDER)/wireframe --animation $@

$(CHAIR_RENDER)/volume.gif: $(CHAIR_HIERARCHY) $(CHAIR_TRAJ) $$(call settings,$(CHAIR_OUT)/.settings/volume,RENDER CHAIR_VOLUME_STEP CHAIR_VOLUME_OPTS) | tools
	@mkdir -p $(CHAIR_RENDER)
	$(CT) $(RENDER) $< $(word 2,$^) --level $(CHAIR_LEVEL) --mode volume --ground $(CHAIR_VOLUME_OPTS) \
	  --frames 0-935:$(CHAIR_VOLUME_STEP) --size 256x256 -o $(CHAIR_RENDER)/volume --animation $@

$(CHAIR_RENDER)/energies.png: $(CHAIR_TRAJ) $$(call settings,$(CHAIR_OUT)/.settings/plot,PLOT) | tools
	@mkdir -p $(CHAIR_RENDER)
	$(CT) $(PLOT) energies $< -o $@

CHAIR_PRODUCTS := $(CHAIR_RENDER)/wireframe.gif $(CHAIR_RENDER)/volume.gif $(CHAIR_RENDER)/energies.png

$(CHAIR_OUT)/summary.md: $(CHAIR_PRODUCTS) pipelines/summary.sh
	bash pipelines/summary.sh chair $(CHAIR_OUT) $(INFO) > $@.tmp && mv $@.tmp $@

chair: $(CHAIR_OUT)/summary.md
	@echo "chair pipeline done: $(CHAIR_OUT)/summary.md"
