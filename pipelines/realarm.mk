# `make realarm` (issue 11): the Panda with a seeded calibration error as the "real" arm, seen only
# through 2,000 measurements and as a plant in the loop; rows (a)-(e) of the issue, all judged on the
# real arm. Every step is a file in out/realarm/ (a rerun skips what is done); the report goes to
# reports/realarm/README.md with errors.png. RA_TARGETS=100 makes a quick run.
RA := out/realarm
RA_REPORT := reports/realarm
RA_PY := $(BIN)/python -m pipelines.realarm
RA_TARGETS ?= 1000
RA_MEASUREMENTS ?= 2000
RA_RESTARTS ?= 4
RA_ITERATIONS ?= 150
RA_EPOCHS ?= 100
# plant rows are the cost: restarts wake only when a target's first start stalls, and the learned solvers
# take model-only steps between two measured poses (eq. 4's desired output held fixed)
RA_FRUGAL := --lazy-restarts
RA_PLANT := --plant $(RA)/real.urdf --plant-ee-link panda_hand
RA_SOLVE = --targets $(RA)/targets.parquet --iterations $(RA_ITERATIONS) --restarts $(RA_RESTARTS) --seed 1 $(RA_FRUGAL)
RA_LM := --method lm --inner-steps 5
RA_GRADIENT := --method gradient --eta 0.5 --metric-every 1 --inner-steps 10

.PHONY: realarm
realarm: $(RA_REPORT)/README.md
	@echo
	@echo "realarm report: $(RA_REPORT)/README.md"

# the nominal model: the bench's recipe
$(RA)/nominal-data.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples 20000 --seed 0 --out $@

$(RA)/nominal-model.pt: $(RA)/nominal-data.parquet
	$(call train_model,$@,--data $< --epochs $(RA_EPOCHS) --seed 0)

# the real arm, its measurements (as a tracker gives them) and reachable targets of it
$(RA)/real.urdf: pipelines/realarm.py $(STAMP)
	$(RA_PY) perturb --out $@

$(RA)/measurements.csv: $(RA)/real.urdf
	$(RA_PY) measure --real $< --samples $(RA_MEASUREMENTS) --out $@

$(RA)/targets.parquet: $(RA)/real.urdf
	$(RA_PY) targets --real $< --n $(RA_TARGETS) --out $@

# the measured arm: its length is the nominal URDF's, so the nominal model's outputs mean the same on it
$(RA)/measured.parquet: $(RA)/measurements.csv
	$(DCMIK) gen-data --measurements $< --arm-length $$($(RA_PY) scale) --out $@

$(RA)/finetuned-model.pt: $(RA)/measured.parquet $(RA)/nominal-model.pt
	$(call train_model,$@,--data $< --init-from $(RA)/nominal-model.pt --epochs 30 --skip-stages 2 --seed 0)

$(RA)/measured-model.pt: $(RA)/measured.parquet
	$(call train_model,$@,--data $< --epochs 150 --seed 0)

# the rows
$(RA)/a-exact.parquet: $(RA)/targets.parquet
	$(DCMIK) solve --urdf franka_panda/panda.urdf --ee-link panda_hand --method exact $(RA_SOLVE) --out $@

$(RA)/b-lm.parquet: $(RA)/targets.parquet $(RA)/nominal-model.pt
	$(DCMIK) solve --model $(RA)/nominal-model.pt $(RA_LM) $(RA_PLANT) $(RA_SOLVE) --out $@

$(RA)/b-gradient.parquet: $(RA)/targets.parquet $(RA)/nominal-model.pt
	$(DCMIK) solve --model $(RA)/nominal-model.pt $(RA_GRADIENT) $(RA_PLANT) $(RA_SOLVE) --out $@

$(RA)/c-lm.parquet: $(RA)/targets.parquet $(RA)/finetuned-model.pt
	$(DCMIK) solve --model $(RA)/finetuned-model.pt $(RA_LM) $(RA_PLANT) $(RA_SOLVE) --out $@

$(RA)/d-lm.parquet: $(RA)/targets.parquet $(RA)/measured-model.pt
	$(DCMIK) solve --model $(RA)/measured-model.pt $(RA_LM) $(RA_PLANT) $(RA_SOLVE) --out $@

$(RA)/e-fd.parquet: $(RA)/targets.parquet $(RA)/measured.parquet
	$(DCMIK) solve --data $(RA)/measured.parquet --method fd $(RA_PLANT) $(RA_SOLVE) --out $@

RA_ROWS := a-exact b-lm b-gradient c-lm d-lm e-fd
$(RA_REPORT)/README.md: $(foreach r,$(RA_ROWS),$(RA)/$(r).parquet) pipelines/realarm.py
	$(RA_PY) report --dir $(RA) --real $(RA)/real.urdf --out $(RA_REPORT)
