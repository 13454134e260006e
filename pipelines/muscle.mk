# The muscle pipeline (the paper's anconeus case study, sections 5-6).
# Stages are file targets; variables select tools, options and data.
MUSCLE_OUT := $(OUT)/muscle

muscle: build
	@mkdir -p $(MUSCLE_OUT)
	@echo "muscle pipeline: $(MUSCLE_OUT)"

# --- dynamics ---
# Static load cases (the paper's Fig. 4), a global direct run at a coarse
# level, local modal runs at three resolutions on top of it, refinement of
# the coarse run onto the finer levels, and the comparison table.
# Inputs from earlier stages (names as in their blocks):
#   $(MUSCLE_OUT)/hierarchy.h5, $(MUSCLE_OUT)/system_<L>.h5,
#   $(MUSCLE_OUT)/modes_region_<L>.h5 (vx-modes --region).
DYN_COARSE ?= 8
DYN_LEVELS ?= 8 4 2
DYN_FORCE ?= 0,0,1000
DYN_STATIC_FORCES := 0 500 750 1000
DYN_SIM_FLAGS ?= --duration 0.21 --dt 1e-3 --frame-every 10

$(MUSCLE_OUT)/static_%N.h5: $(MUSCLE_OUT)/system_$(DYN_COARSE).h5 | build
	$(BIN)/vx-simulate $< --method static --force 0,0,$* -o $@

$(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5: $(MUSCLE_OUT)/system_$(DYN_COARSE).h5 | build
	$(BIN)/vx-simulate $< --method direct --scheme newmark --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/local_s%.h5: $(MUSCLE_OUT)/system_%.h5 $(MUSCLE_OUT)/modes_region_%.h5 \
		$(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5 $(MUSCLE_OUT)/hierarchy.h5 | build
	$(BIN)/vx-simulate $< --method modal --region --modes $(word 2,$^) \
	  --base $(word 3,$^) --hierarchy $(word 4,$^) --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/refined_s%.h5: $(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5 $(MUSCLE_OUT)/hierarchy.h5 \
		$(MUSCLE_OUT)/system_%.h5 | build
	$(BIN)/vx-refine $< --hierarchy $(word 2,$^) --to $* --system $(word 3,$^) -o $@

$(MUSCLE_OUT)/direct_fine_s%.h5: $(MUSCLE_OUT)/system_%.h5 | build
	$(BIN)/vx-simulate $< --method direct --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

# Refined-from-coarse against simulated-at-level, at the finest of DYN_LEVELS.
DYN_FINE := $(lastword $(DYN_LEVELS))
$(MUSCLE_OUT)/compare_s$(DYN_FINE).txt: $(MUSCLE_OUT)/direct_fine_s$(DYN_FINE).h5 \
		$(MUSCLE_OUT)/refined_s$(DYN_FINE).h5 | build
	$(BIN)/vx-compare $< $(word 2,$^) --table --json $(@:.txt=.json) > $@

muscle-dynamics: $(foreach f,$(DYN_STATIC_FORCES),$(MUSCLE_OUT)/static_$(f)N.h5) \
		$(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5 \
		$(foreach l,$(DYN_LEVELS),$(MUSCLE_OUT)/local_s$(l).h5) \
		$(MUSCLE_OUT)/compare_s$(DYN_FINE).txt
.PHONY: muscle-dynamics
muscle: muscle-dynamics
# --- pyramid ---
# Multiresolution hierarchy of the segmented muscle (paper Table 1). The fixed
# (bottom) and loaded (top) node sets use vx-pyramid's defaults: the nodes
# within 0.1 mm of each end of the muscle along its principal axis
# (its lowest and highest points, as in the paper; counts resemble Table 1).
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

$(MUSCLE_OUT)/system_%.h5: $(MUSCLE_OUT)/hierarchy.h5
	$(BIN)/vx-assemble $< --level $* -o $@ $(FEM_ASSEMBLE_OPTS)

$(MUSCLE_OUT)/modes_%.h5: $(MUSCLE_OUT)/system_%.h5
	$(BIN)/vx-modes $< --modes $(FEM_MODES) -o $@ $(FEM_MODES_OPTS)

.PHONY: muscle-fem
muscle-fem: $(foreach s,$(FEM_LEVELS),$(MUSCLE_OUT)/system_$(s).h5) \
            $(foreach s,$(FEM_MODES_LEVELS),$(MUSCLE_OUT)/modes_$(s).h5)
# --- render ---
# Frames + GIF of the muscle (shaded surface coloured by von Mises stress,
# global colour range so the animation does not flicker), a volume-rendered
# view, and the plots. The lead may rename the input variables to match the
# simulate/refine/modes blocks.
MUSCLE_HIERARCHY ?= $(MUSCLE_OUT)/hierarchy.h5
MUSCLE_RENDER_TRAJ ?= $(MUSCLE_OUT)/trajectory.h5
MUSCLE_RENDER_LEVEL ?= 2
MUSCLE_MODES ?= $(MUSCLE_OUT)/modes.h5
MUSCLE_RENDER := $(MUSCLE_OUT)/render

$(MUSCLE_RENDER)/surface.gif: $(MUSCLE_HIERARCHY) $(MUSCLE_RENDER_TRAJ) $(BIN)/vx-render
	@mkdir -p $(MUSCLE_RENDER)
	$(BIN)/vx-render $(MUSCLE_HIERARCHY) $(MUSCLE_RENDER_TRAJ) --level $(MUSCLE_RENDER_LEVEL) \
	  --mode surface --smooth --range global --size 512x512 -o $(MUSCLE_RENDER)/surface --animation $@
$(MUSCLE_RENDER)/volume.gif: $(MUSCLE_HIERARCHY) $(MUSCLE_RENDER_TRAJ) $(BIN)/vx-render
	@mkdir -p $(MUSCLE_RENDER)
	$(BIN)/vx-render $(MUSCLE_HIERARCHY) $(MUSCLE_RENDER_TRAJ) --level $(MUSCLE_RENDER_LEVEL) \
	  --mode volume --range global --size 384x384 -o $(MUSCLE_RENDER)/volume --animation $@
$(MUSCLE_RENDER)/energies.png: $(MUSCLE_RENDER_TRAJ) $(BIN)/vx-plot
	@mkdir -p $(MUSCLE_RENDER)
	$(BIN)/vx-plot energies $(MUSCLE_RENDER_TRAJ) -o $@
$(MUSCLE_RENDER)/loaded_displacement.png: $(MUSCLE_HIERARCHY) $(MUSCLE_RENDER_TRAJ) $(BIN)/vx-plot
	@mkdir -p $(MUSCLE_RENDER)
	$(BIN)/vx-plot displacement $(MUSCLE_RENDER_TRAJ) --set loaded --hierarchy $(MUSCLE_HIERARCHY) --component z -o $@
$(MUSCLE_RENDER)/spectrum.png: $(MUSCLE_MODES) $(BIN)/vx-plot
	@mkdir -p $(MUSCLE_RENDER)
	$(BIN)/vx-plot spectrum $(MUSCLE_MODES) -o $@

muscle-render: $(MUSCLE_RENDER)/surface.gif $(MUSCLE_RENDER)/volume.gif \
  $(MUSCLE_RENDER)/energies.png $(MUSCLE_RENDER)/loaded_displacement.png $(MUSCLE_RENDER)/spectrum.png
.PHONY: muscle-render
# --- end render ---
