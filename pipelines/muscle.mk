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
#   $(MUSCLE_OUT)/hierarchy.h5, $(MUSCLE_OUT)/system_s<L>.h5,
#   $(MUSCLE_OUT)/modes_region_s<L>.h5 (vx-modes --region).
DYN_COARSE ?= 8
DYN_LEVELS ?= 8 4 2
DYN_FORCE ?= 0,0,1000
DYN_STATIC_FORCES := 0 500 750 1000
DYN_SIM_FLAGS ?= --duration 0.21 --dt 1e-3 --frame-every 10

$(MUSCLE_OUT)/static_%N.h5: $(MUSCLE_OUT)/system_s$(DYN_COARSE).h5 | build
	$(BIN)/vx-simulate $< --method static --force 0,0,$* -o $@

$(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5: $(MUSCLE_OUT)/system_s$(DYN_COARSE).h5 | build
	$(BIN)/vx-simulate $< --method direct --scheme newmark --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/local_s%.h5: $(MUSCLE_OUT)/system_s%.h5 $(MUSCLE_OUT)/modes_region_s%.h5 \
		$(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5 $(MUSCLE_OUT)/hierarchy.h5 | build
	$(BIN)/vx-simulate $< --method modal --region --modes $(word 2,$^) \
	  --base $(word 3,$^) --hierarchy $(word 4,$^) --force $(DYN_FORCE) $(DYN_SIM_FLAGS) -o $@

$(MUSCLE_OUT)/refined_s%.h5: $(MUSCLE_OUT)/direct_s$(DYN_COARSE).h5 $(MUSCLE_OUT)/hierarchy.h5 \
		$(MUSCLE_OUT)/system_s%.h5 | build
	$(BIN)/vx-refine $< --hierarchy $(word 2,$^) --to $* --system $(word 3,$^) -o $@

$(MUSCLE_OUT)/direct_fine_s%.h5: $(MUSCLE_OUT)/system_s%.h5 | build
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
