# The chair pipeline (the paper's falling voxelized chair, section 4).
CHAIR_OUT := $(OUT)/chair

chair: build
	@mkdir -p $(CHAIR_OUT)
	@echo "chair pipeline: $(CHAIR_OUT)"
