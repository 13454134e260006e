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
