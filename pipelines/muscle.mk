# The muscle pipeline: the paper's anconeus case study (sections 2, 5, 6).
#
#   phantom slices -> vx-segment -> vx-pyramid (16..1) -> vx-assemble (per level)
#   -> static loads 0/500/750/1000 N at level 4 (Fig. 4)
#   -> direct integration of a sudden force at level 8 (Fig. 5)
#   -> local modal deformation at levels 8, 4, 2 on top of it (Fig. 6)
#   -> vx-refine of the level-8 run to level 2 -> vx-compare with a level-2 run
#   -> frames and GIFs.
#
# Every stage is a file target; variables choose tools, options and data:
#   SLICES=path     run on your own scan: a DICOM series directory, a NIfTI or
#                   NRRD file, or a slice directory, with SEED_VOXEL=i,j,k
#                   inside the target object; SPACING=x,y,z (metres) only
#                   where the scan records no voxel size (slices, raw)
#   LABELMAP=path   start from an existing segmentation instead (vx-labels):
#                   LABEL=values-or-names (default all nonzero), LUT=table
#   SEGMENT=prog    replace vx-segment (likewise PYRAMID, ASSEMBLE, MODES,
#                   SIMULATE, REFINE, COMPARE, RENDER, PLOT)
#   METHOD=direct|modal   how the level-8 global run is computed
MUSCLE_OUT := $(OUT)/muscle
# Stage settings files are written as they are read (Makefile: settings);
# this only tells make that they need no recipe.
$(MUSCLE_OUT)/.settings/%: ;
MT = bash pipelines/timed.sh $(MUSCLE_OUT)/timings.tsv
MUSCLE_CONFIG := pipelines/muscle.toml
MUSCLE_MATERIAL := pipelines/muscle-material.toml

PHANTOM ?= $(BIN)/vx-phantom
SEGMENT ?= $(BIN)/vx-segment
PYRAMID ?= $(BIN)/vx-pyramid
ASSEMBLE ?= $(BIN)/vx-assemble
MODES ?= $(BIN)/vx-modes
SIMULATE ?= $(BIN)/vx-simulate
REFINE ?= $(BIN)/vx-refine
COMPARE ?= $(BIN)/vx-compare
RENDER ?= $(BIN)/vx-render
PLOT ?= $(BIN)/vx-plot
INFO := $(BIN)/vx-info
METHOD ?= direct

# --- segment ---
# vx-phantom writes the MRI-like slice stack (0.33 x 0.33 x 1 mm, 140x220x71)
# and its ground truth; phantom.txt (dims, spacing, seed voxel) is the stamp.
MUSCLE_NOISE ?= 0.03
MUSCLE_PHANTOM_SEED ?= 1
MUSCLE_PHANTOM_OPTS ?=
MUSCLE_SEGMENT_OPTS ?=
MUSCLE_LABELS := $(MUSCLE_OUT)/labels.h5

ifeq ($(SLICES),)
MUSCLE_SLICES := $(MUSCLE_OUT)/slices
MUSCLE_SEED_ARG = --seed $$(awk '/^seed /{print $$2}' $(MUSCLE_OUT)/phantom.txt)
# The phantom's own spacing (it changes with --scale).
SPACING = $$(awk '/^spacing /{print $$2}' $(MUSCLE_OUT)/phantom.txt)
MUSCLE_SLICES_STAMP := $(MUSCLE_OUT)/phantom.txt
$(MUSCLE_OUT)/phantom.txt: $$(call settings,$(MUSCLE_OUT)/.settings/phantom,PHANTOM MUSCLE_NOISE MUSCLE_PHANTOM_SEED MUSCLE_PHANTOM_OPTS) | tools
	@mkdir -p $(MUSCLE_OUT)
	$(MT) $(PHANTOM) muscle -o $(MUSCLE_SLICES) --truth $(MUSCLE_OUT)/truth.h5 \
	  --noise $(MUSCLE_NOISE) --seed $(MUSCLE_PHANTOM_SEED) $(MUSCLE_PHANTOM_OPTS) > $@.tmp && mv $@.tmp $@
else
MUSCLE_SLICES := $(SLICES)
MUSCLE_SEED_ARG = $(if $(SEED_VOXEL),--seed $(SEED_VOXEL))
# A directory's files, or the file itself.
MUSCLE_SLICES_STAMP := $(if $(wildcard $(SLICES)/.),$(wildcard $(SLICES)/*),$(SLICES))
endif
MUSCLE_SPACING_ARG = $(if $(SPACING),--spacing $(SPACING))

ifeq ($(LABELMAP),)
$(MUSCLE_LABELS): $(MUSCLE_SLICES_STAMP) $$(call settings,$(MUSCLE_OUT)/.settings/segment,SEGMENT MUSCLE_SEGMENT_OPTS SLICES SPACING SEED_VOXEL) | tools
	@mkdir -p $(MUSCLE_OUT)
	$(MT) $(SEGMENT) $(MUSCLE_SLICES) -o $@ $(MUSCLE_SPACING_ARG) $(MUSCLE_SEED_ARG) $(MUSCLE_SEGMENT_OPTS)
else
LABELS_TOOL ?= $(BIN)/vx-labels
MUSCLE_LABELS_OPTS ?=
$(MUSCLE_LABELS): $(LABELMAP) $(LUT) $$(call settings,$(MUSCLE_OUT)/.settings/labels,LABELS_TOOL LABELMAP LABEL LUT SPACING SEED_VOXEL MUSCLE_LABELS_OPTS) | tools
	@mkdir -p $(MUSCLE_OUT)
	$(MT) $(LABELS_TOOL) $(LABELMAP) -o $@ $(if $(LABEL),--label $(LABEL)) $(if $(LUT),--lut $(LUT)) \
	  $(MUSCLE_SPACING_ARG) $(MUSCLE_SEED_ARG) $(MUSCLE_LABELS_OPTS)
endif

# --- pyramid ---
# Multiresolution hierarchy (the paper's Table 1). Fixed (bottom) and loaded
# (top) regions: the scan's boundary faces within 4 mm of each end of the
# muscle along its principal axis, resolved once and inherited by every
# level (vx-pyramid's default --region faces), so every level poses the same
# problem: the load a uniform traction over the top faces (same resultant
# and moment), every level covering the whole muscle with the scan's mass.
# Add "--fill 0.5 --region nodes" for the paper's thresholded levels with
# per-level node sets.
MUSCLE_LEVELS ?= 1,2,4,8,16
MUSCLE_PYRAMID_OPTS ?= --fixed bottom:long:4mm --loaded top:long:4mm
MUSCLE_HIERARCHY := $(MUSCLE_OUT)/hierarchy.h5
$(MUSCLE_HIERARCHY): $(MUSCLE_LABELS) $$(call settings,$(MUSCLE_OUT)/.settings/pyramid,PYRAMID MUSCLE_LEVELS MUSCLE_PYRAMID_OPTS) | tools
	$(MT) $(PYRAMID) $< -o $@ --levels $(MUSCLE_LEVELS) $(MUSCLE_PYRAMID_OPTS)
	$(INFO) $@ > $(MUSCLE_OUT)/hierarchy.txt

# --- fem ---
# K, M per level with the pipeline's material table (pipelines/muscle-material.toml),
# then the lowest vibration modes, and region modes for local deformation.
FEM_MODES ?= 20
# Linear solver of vx-modes and vx-simulate: auto is multigrid above 100,000
# free DOFs (levels 1 and 2 of a real scan), the sparse Cholesky below.
MUSCLE_SOLVER ?= auto
# The incompatible-modes brick: a coarse level in bending stays close to the
# fine one (the trilinear brick locks; docs/formats.md, vx-assemble --help).
MUSCLE_ASSEMBLE_OPTS ?= --material $(MUSCLE_MATERIAL) --alpha 8 --element incompatible-modes
$(MUSCLE_OUT)/system_%.h5: $(MUSCLE_HIERARCHY) $(MUSCLE_MATERIAL) $$(call settings,$(MUSCLE_OUT)/.settings/assemble,ASSEMBLE MUSCLE_ASSEMBLE_OPTS) | tools
	$(MT) $(ASSEMBLE) $< --level $* -o $@ $(MUSCLE_ASSEMBLE_OPTS)

$(MUSCLE_OUT)/modes_%.h5: $(MUSCLE_OUT)/system_%.h5 $$(call settings,$(MUSCLE_OUT)/.settings/modes,MODES FEM_MODES MUSCLE_SOLVER) | tools
	$(MT) $(MODES) $< --modes $(FEM_MODES) --solver $(MUSCLE_SOLVER) -o $@

# Local deformation region: a box (metres, x0,y0,z0,x1,y1,z1) holding the
# loaded (top) end of the phantom muscle, which runs along z from 3 to 68 mm.
MUSCLE_REGION ?= -1,-1,0.045,1,1,1
$(MUSCLE_OUT)/modes_region_%.h5: $(MUSCLE_OUT)/system_%.h5 $(MUSCLE_CONFIG) $$(call settings,$(MUSCLE_OUT)/.settings/modes_region,MODES FEM_MODES MUSCLE_REGION) | tools
	$(MT) $(MODES) $< --modes $(FEM_MODES) --region $(MUSCLE_REGION) -o $@

# --- dynamics ---
# Static load cases (Fig. 4) at level 4; a sudden force at level 8 (Fig. 5);
# local modal runs at levels 8, 4, 2 on top of the level-8 run (Fig. 6);
# the level-8 run refined to level 2 and compared with a level-2 run.
STATIC_LEVEL ?= 4
STATIC_FORCES ?= 0 500 750 1000
# Force direction (unit vector): along the muscle's axis (z), pulling the top
# end away from the fixed bottom, as a muscle's line of action.
FORCE_DIR ?= 0,0,1
DYN_COARSE ?= 8
DYN_FORCE ?= 0,0,1000
DYN_LOCAL_LEVELS ?= 8 4 2
DYN_FINE ?= 2
DYN_SIM_FLAGS ?= --scenario $(MUSCLE_CONFIG)
# Direct integration: Newmark's average acceleration, second order and
# without numerical damping, at the scenario's accuracy step (dt from the
# level's modes; vx-simulate prints the estimated time-discretization
# error). DYN_SCHEME=seed is the paper's eqs. 15-18: first order, it damps
# the response it does not resolve (docs/dynamics.md, "Time step").
DYN_SCHEME ?= newmark

force_vec = $(shell echo "$(FORCE_DIR)" | awk -F, -v f=$(1) '{printf "%.9g,%.9g,%.9g", $$1*f, $$2*f, $$3*f}')

$(MUSCLE_OUT)/static_%N.h5: $(MUSCLE_OUT)/system_$(STATIC_LEVEL).h5 $$(call settings,$(MUSCLE_OUT)/.settings/static,SIMULATE STATIC_LEVEL FORCE_DIR MUSCLE_SOLVER) | tools
	$(MT) $(SIMULATE) $< --method static --force $(call force_vec,$*) --solver $(MUSCLE_SOLVER) -o $@

ifeq ($(METHOD),modal)
$(MUSCLE_OUT)/global_s$(DYN_COARSE).h5: $(MUSCLE_OUT)/system_$(DYN_COARSE).h5 $(MUSCLE_OUT)/modes_$(DYN_COARSE).h5 $(MUSCLE_CONFIG) $$(call settings,$(MUSCLE_OUT)/.settings/global,SIMULATE METHOD DYN_FORCE DYN_SIM_FLAGS MUSCLE_SOLVER) | tools
	$(MT) $(SIMULATE) $< --method modal --modes $(word 2,$^) --force $(DYN_FORCE) --solver $(MUSCLE_SOLVER) $(DYN_SIM_FLAGS) -o $@
else
$(MUSCLE_OUT)/global_s$(DYN_COARSE).h5: $(MUSCLE_OUT)/system_$(DYN_COARSE).h5 $(MUSCLE_OUT)/modes_$(DYN_COARSE).h5 $(MUSCLE_CONFIG) $$(call settings,$(MUSCLE_OUT)/.settings/global,SIMULATE METHOD DYN_FORCE DYN_SCHEME DYN_SIM_FLAGS MUSCLE_SOLVER) | tools
	$(MT) $(SIMULATE) $< --method direct --scheme $(DYN_SCHEME) --modes $(word 2,$^) --force $(DYN_FORCE) --solver $(MUSCLE_SOLVER) $(DYN_SIM_FLAGS) -o $@
endif

$(MUSCLE_OUT)/local_s%.h5: $(MUSCLE_OUT)/system_%.h5 $(MUSCLE_OUT)/modes_region_%.h5 \
		$(MUSCLE_OUT)/global_s$(DYN_COARSE).h5 $(MUSCLE_HIERARCHY) $(MUSCLE_CONFIG) \
		$$(call settings,$(MUSCLE_OUT)/.settings/local,SIMULATE DYN_FORCE DYN_SIM_FLAGS) | tools
	$(MT) $(SIMULATE) $< --method modal --region --modes $(word 2,$^) \
	  --base $(word 3,$^) --hierarchy $(word 4,$^) --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/refined_s%.h5: $(MUSCLE_OUT)/global_s$(DYN_COARSE).h5 $(MUSCLE_HIERARCHY) \
		$(MUSCLE_OUT)/system_%.h5 $$(call settings,$(MUSCLE_OUT)/.settings/refine,REFINE) | tools
	$(MT) $(REFINE) $< --hierarchy $(word 2,$^) --to $* --system $(word 3,$^) -o $@

$(MUSCLE_OUT)/direct_s%.h5: $(MUSCLE_OUT)/system_%.h5 $(MUSCLE_OUT)/modes_%.h5 $(MUSCLE_CONFIG) $$(call settings,$(MUSCLE_OUT)/.settings/direct,SIMULATE DYN_FORCE DYN_SCHEME DYN_SIM_FLAGS MUSCLE_SOLVER) | tools
	$(MT) $(SIMULATE) $< --method direct --scheme $(DYN_SCHEME) --modes $(word 2,$^) --force $(DYN_FORCE) --solver $(MUSCLE_SOLVER) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/compare_s$(DYN_FINE).txt: $(MUSCLE_OUT)/direct_s$(DYN_FINE).h5 \
		$(MUSCLE_OUT)/refined_s$(DYN_FINE).h5 $$(call settings,$(MUSCLE_OUT)/.settings/compare,COMPARE) | tools
	$(MT) $(COMPARE) $< $(word 2,$^) --table --json $(@:.txt=.json) > $@

# Convergence over the levels (issue: one physical problem on every level):
# the static 1000 N case on every level, each mapped to the reference level
# and compared with it; the table also lists each level's strain energy and
# loaded-surface mean displacement.
CONV_LEVELS ?= 16 8 4 2
CONV_REF ?= 1
$(MUSCLE_OUT)/conv_s%.h5: $(MUSCLE_OUT)/system_%.h5 $$(call settings,$(MUSCLE_OUT)/.settings/static,SIMULATE STATIC_LEVEL FORCE_DIR MUSCLE_SOLVER) | tools
	$(MT) $(SIMULATE) $< --method static --force $(call force_vec,1000) --solver $(MUSCLE_SOLVER) -o $@

$(MUSCLE_OUT)/compare_static.txt: $(MUSCLE_OUT)/conv_s$(CONV_REF).h5 $(foreach l,$(CONV_LEVELS),$(MUSCLE_OUT)/conv_s$(l).h5) \
		$(MUSCLE_HIERARCHY) $$(call settings,$(MUSCLE_OUT)/.settings/convergence,COMPARE CONV_LEVELS CONV_REF) | tools
	$(MT) $(COMPARE) $< $(foreach l,$(CONV_LEVELS) $(CONV_REF),$(MUSCLE_OUT)/conv_s$(l).h5) --hierarchy $(MUSCLE_HIERARCHY) --table --json $(@:.txt=.json) > $@

# --- render ---
MUSCLE_RENDER := $(MUSCLE_OUT)/render
MUSCLE_SIZE ?= 384x384
MUSCLE_CAMERA ?= --azimuth 60 --elevation 20

$(MUSCLE_RENDER)/static_%N.png: $(MUSCLE_HIERARCHY) $(MUSCLE_OUT)/static_%N.h5 $$(call settings,$(MUSCLE_OUT)/.settings/render,RENDER MUSCLE_SIZE MUSCLE_CAMERA) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(RENDER) $< $(word 2,$^) --level $(STATIC_LEVEL) --mode surface --smooth --size $(MUSCLE_SIZE) \
	  $(MUSCLE_CAMERA) -o $(MUSCLE_RENDER)/static_$*N
	cp $(MUSCLE_RENDER)/static_$*N/frame_00001.png $@

$(MUSCLE_RENDER)/global_s$(DYN_COARSE).gif: $(MUSCLE_HIERARCHY) $(MUSCLE_OUT)/global_s$(DYN_COARSE).h5 $$(call settings,$(MUSCLE_OUT)/.settings/render,RENDER MUSCLE_SIZE MUSCLE_CAMERA) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(RENDER) $< $(word 2,$^) --level $(DYN_COARSE) --mode surface --size $(MUSCLE_SIZE) \
	  $(MUSCLE_CAMERA) -o $(MUSCLE_RENDER)/global_s$(DYN_COARSE) --animation $@

$(MUSCLE_RENDER)/local_s%.gif: $(MUSCLE_HIERARCHY) $(MUSCLE_OUT)/local_s%.h5 $$(call settings,$(MUSCLE_OUT)/.settings/render,RENDER MUSCLE_SIZE MUSCLE_CAMERA) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(RENDER) $< $(word 2,$^) --level $* --mode surface --size $(MUSCLE_SIZE) \
	  $(MUSCLE_CAMERA) -o $(MUSCLE_RENDER)/local_s$* --animation $@

$(MUSCLE_RENDER)/refined_volume_s%.gif: $(MUSCLE_HIERARCHY) $(MUSCLE_OUT)/refined_s%.h5 $$(call settings,$(MUSCLE_OUT)/.settings/render_volume,RENDER MUSCLE_CAMERA) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(RENDER) $< $(word 2,$^) --level $* --mode volume --size 256x256 \
	  $(MUSCLE_CAMERA) -o $(MUSCLE_RENDER)/refined_volume_s$* --animation $@

$(MUSCLE_RENDER)/energies.png: $(MUSCLE_OUT)/global_s$(DYN_COARSE).h5 $$(call settings,$(MUSCLE_OUT)/.settings/plot,PLOT) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(PLOT) energies $< -o $@

$(MUSCLE_RENDER)/loaded_displacement.png: $(MUSCLE_HIERARCHY) $(MUSCLE_OUT)/global_s$(DYN_COARSE).h5 $$(call settings,$(MUSCLE_OUT)/.settings/plot,PLOT) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(PLOT) displacement $(word 2,$^) --set loaded --hierarchy $< -o $@

$(MUSCLE_RENDER)/spectrum.png: $(MUSCLE_OUT)/modes_$(DYN_COARSE).h5 $$(call settings,$(MUSCLE_OUT)/.settings/plot,PLOT) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(PLOT) spectrum $< -o $@

# The convergence table's relative L2 against the voxel size, log-log.
$(MUSCLE_RENDER)/convergence.png: $(MUSCLE_OUT)/compare_static.txt $$(call settings,$(MUSCLE_OUT)/.settings/plot,PLOT) | tools
	@mkdir -p $(MUSCLE_RENDER)
	$(MT) $(PLOT) convergence $< --columns level,max_rel_l2 -o $@

MUSCLE_PRODUCTS := \
  $(foreach f,$(STATIC_FORCES),$(MUSCLE_RENDER)/static_$(f)N.png) \
  $(MUSCLE_RENDER)/global_s$(DYN_COARSE).gif \
  $(foreach l,$(DYN_LOCAL_LEVELS),$(MUSCLE_RENDER)/local_s$(l).gif) \
  $(MUSCLE_RENDER)/refined_volume_s$(DYN_FINE).gif \
  $(MUSCLE_RENDER)/energies.png $(MUSCLE_RENDER)/loaded_displacement.png $(MUSCLE_RENDER)/spectrum.png \
  $(MUSCLE_OUT)/compare_s$(DYN_FINE).txt $(MUSCLE_OUT)/compare_static.txt $(MUSCLE_RENDER)/convergence.png

# --- summary ---
$(MUSCLE_OUT)/summary.md: $(MUSCLE_PRODUCTS) pipelines/summary.sh
	bash pipelines/summary.sh muscle $(MUSCLE_OUT) $(INFO) > $@.tmp && mv $@.tmp $@

muscle: $(MUSCLE_OUT)/summary.md
	@echo "muscle pipeline done: $(MUSCLE_OUT)/summary.md"
