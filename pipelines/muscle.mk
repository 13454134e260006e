# The muscle pipeline (the paper's anconeus case study, sections 5-6).
# Stages are file targets; variables select tools, options and data.
MUSCLE_OUT := $(OUT)/muscle

muscle: build
	@mkdir -p $(MUSCLE_OUT)
	@echo "muscle pipeline: $(MUSCLE_OUT)"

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
