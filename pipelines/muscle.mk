# The muscle pipeline (the paper's anconeus case study, sections 5-6).
# Stages are file targets; variables select tools, options and data.
MUSCLE_OUT := $(OUT)/muscle

muscle: build
	@mkdir -p $(MUSCLE_OUT)
	@echo "muscle pipeline: $(MUSCLE_OUT)"
