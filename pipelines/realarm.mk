# `make realarm` (and moves per target): the Panda and four "real" arms that differ from it (plants:
# geometric, transmission, compliance, all), each seen through N noisy measurements (the budget) and as
# a plant in the loop. For every plant and budget: calibrate the URDF, train the residual DCMs, solve
# with every method open loop and in the loop at two tolerances, judge every answer on the plant.
# Every step is a file under out/realarm/ (a rerun skips what is done); the report goes to
# reports/realarm/README.md. A smaller run: RA_CASES="geometric/3000 all/10000" RA_TARGETS=200. The
# moves per target alone (both plant policies, default settings; reports/realarm/moves.md):
# make realarm-moves RA_CASES=all/1000 RA_TARGETS=200.
RA := out/realarm
RA_REPORT := reports/realarm
RA_PY := $(BIN)/python -m pipelines.realarm
RA_NOMINAL := franka_panda/panda.urdf
RA_EE := panda_hand
RA_CASES ?= $(foreach p,geometric transmission compliance all,$(foreach n,1000 3000 10000,$(p)/$(n)))
RA_TARGETS ?= 1000
RA_RESTARTS ?= 4
RA_ITERATIONS ?= 150
RA_EPOCHS ?= 100
RA_FT_EPOCHS ?= 30
RA_MEASURED_EPOCHS ?= 150
# the residual is smooth and small: a small DCM, few epochs
RA_RES_TRAIN ?= --blocks 16 --cells 2 --epochs 40
RA_ROWS ?= exact-nominal exact-cal fd dcm-nominal dcm-finetuned dcm-measured res-nominal-lm res-nominal-gradient res-cal-lm res-cal-gradient
RA_MODES ?= open loose tight

RA_PLANTS := $(sort $(foreach c,$(RA_CASES),$(firstword $(subst /, ,$(c)))))
RA_SOLVE = --iterations $(RA_ITERATIONS) --restarts $(RA_RESTARTS) --seed 1 --lazy-restarts
RA_LM := --method lm --inner-steps 5
RA_GRADIENT := --method gradient --eta 0.5 --metric-every 1 --inner-steps 10
# open loop: no plant, the model (or URDF) alone, solved tighter than either tolerance; in the loop: the plant
# at every step (table: --plant-policy per-step, the paper's eq. 4; the moves rows below)
RA_MODE_open := --no-feedback --pos-tol-m 1e-5 --rot-tol 1e-4
RA_MODE_loose := --pos-tol-m 0.00132 --rot-tol 0.01
RA_MODE_tight := --pos-tol-m 0.0001 --rot-tol 0.001
# which modes each row has (fd needs the plant; the rest answer open loop too)
RA_MODES_fd := loose tight
RA_PLANT_ROWS := exact-nominal fd dcm-nominal

.PHONY: realarm
realarm: $(RA_REPORT)/README.md
	@echo
	@echo "realarm report: $(RA_REPORT)/README.md"

# the nominal model (the paper's DCM): the bench's recipe
$(RA)/nominal-data.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf $(RA_NOMINAL) --ee-link $(RA_EE) --samples 20000 --seed 0 --out $@

$(RA)/nominal-model.pt: $(RA)/nominal-data.parquet
	$(call train_model,$@,--data $< --epochs $(RA_EPOCHS) --seed 0)

$(RA)/real.urdf: $(STAMP)
	$(RA_PY) perturb --out $@

# $(1) solution file, $(2) plant folder, $(3) prerequisites, $(4) solve arguments, $(5) mode
define ra_solve_rule
$(1): $(2)/targets.csv $(3)
	$$(DCMIK) solve $(4) --targets $(2)/targets.csv $$(RA_SOLVE) $$(RA_MODE_$(5)) $(if $(filter-out open,$(5)),--plant-policy per-step --plant $(2)/plant.json --plant-ee-link $(RA_EE)) --out $$@
endef
# $(1) folder, $(2) row, $(3) plant folder, $(4) prerequisites, $(5) solve arguments
ra_row = $(foreach m,$(filter $(or $(RA_MODES_$(2)),$(RA_MODES)),$(RA_MODES)),$(eval $(call ra_solve_rule,$(1)/$(2)-$(m).parquet,$(3),$(4),$(5),$(m))))
ra_files = $(foreach m,$(filter $(or $(RA_MODES_$(2)),$(RA_MODES)),$(RA_MODES)),$(1)/$(2)-$(m).parquet)

# --- per plant: the plant, its targets, and the rows that need no measurements
define ra_plant
$(RA)/$(1)/plant.json: $(RA)/real.urdf
	$$(RA_PY) plant --kind $(1) --real $(RA)/real.urdf --out $$@

$(RA)/$(1)/targets.csv: $(RA)/$(1)/plant.json
	$$(RA_PY) targets --plant $$< --n $$(RA_TARGETS) --out $$@
endef
$(foreach p,$(RA_PLANTS),$(eval $(call ra_plant,$(p))))
$(foreach p,$(RA_PLANTS),$(call ra_row,$(RA)/$(p),exact-nominal,$(RA)/$(p),,--urdf $(RA_NOMINAL) --ee-link $(RA_EE) --method exact))
$(foreach p,$(RA_PLANTS),$(call ra_row,$(RA)/$(p),fd,$(RA)/$(p),,--urdf $(RA_NOMINAL) --ee-link $(RA_EE) --method fd))
$(foreach p,$(RA_PLANTS),$(call ra_row,$(RA)/$(p),dcm-nominal,$(RA)/$(p),$(RA)/nominal-model.pt,--model $(RA)/nominal-model.pt $(RA_LM)))

# --- per plant and budget: measurements, calibration, the trained models and their rows
define ra_case
$(RA)/$(1)/measurements.csv: $(RA)/$(2)/plant.json
	$$(RA_PY) measure --plant $$< --samples $(3) --out $$@

$(RA)/$(1)/measured.parquet: $(RA)/$(1)/measurements.csv
	$$(DCMIK) gen-data --measurements $$< --arm-length $$$$($$(RA_PY) scale) --out $$@

$(RA)/$(1)/cal.urdf: $(RA)/$(1)/measurements.csv
	$$(DCMIK) calibrate --urdf $(RA_NOMINAL) --ee-link $(RA_EE) --measurements $$< --report $(RA)/$(1)/cal.json --out $$@

$(RA)/$(1)/res-nominal.pt: $(RA)/$(1)/measured.parquet
	$$(call train_model,$$@,--data $$< --prior $(RA_NOMINAL) --prior-ee-link $(RA_EE) $$(RA_RES_TRAIN) --seed 0)

$(RA)/$(1)/res-cal.pt: $(RA)/$(1)/measured.parquet $(RA)/$(1)/cal.urdf
	$$(call train_model,$$@,--data $$< --prior $(RA)/$(1)/cal.urdf --prior-ee-link $(RA_EE) $$(RA_RES_TRAIN) --seed 0)

$(RA)/$(1)/finetuned.pt: $(RA)/$(1)/measured.parquet $(RA)/nominal-model.pt
	$$(call train_model,$$@,--data $$< --init-from $(RA)/nominal-model.pt --epochs $$(RA_FT_EPOCHS) --skip-stages 2 --seed 0)

$(RA)/$(1)/measured-model.pt: $(RA)/$(1)/measured.parquet
	$$(call train_model,$$@,--data $$< --epochs $$(RA_MEASURED_EPOCHS) --seed 0)
endef
$(foreach c,$(RA_CASES),$(eval $(call ra_case,$(c),$(firstword $(subst /, ,$(c))),$(lastword $(subst /, ,$(c))))))
ra_plant_of = $(RA)/$(firstword $(subst /, ,$(1)))
$(foreach c,$(RA_CASES),$(call ra_row,$(RA)/$(c),exact-cal,$(call ra_plant_of,$(c)),$(RA)/$(c)/cal.urdf,--urdf $(RA)/$(c)/cal.urdf --ee-link $(RA_EE) --method exact))
$(foreach c,$(RA_CASES),$(call ra_row,$(RA)/$(c),dcm-finetuned,$(call ra_plant_of,$(c)),$(RA)/$(c)/finetuned.pt,--model $(RA)/$(c)/finetuned.pt $(RA_LM)))
$(foreach c,$(RA_CASES),$(call ra_row,$(RA)/$(c),dcm-measured,$(call ra_plant_of,$(c)),$(RA)/$(c)/measured-model.pt,--model $(RA)/$(c)/measured-model.pt $(RA_LM)))
$(foreach c,$(RA_CASES),$(foreach r,nominal cal,$(call ra_row,$(RA)/$(c),res-$(r)-lm,$(call ra_plant_of,$(c)),$(RA)/$(c)/res-$(r).pt,--model $(RA)/$(c)/res-$(r).pt $(RA_LM))$(call ra_row,$(RA)/$(c),res-$(r)-gradient,$(call ra_plant_of,$(c)),$(RA)/$(c)/res-$(r).pt,--model $(RA)/$(c)/res-$(r).pt $(RA_GRADIENT))))

# --- moves per target: each row with both plant policies at 0.1 mm / 0.001 rad, default settings
# (no restart or iteration flags): model-first searches on the model and moves the plant to its answers only
RA_POLICIES ?= model-first per-step
RA_MOVE_ROWS ?= exact-nominal exact-cal fd res-nominal-lm res-cal-lm res-cal-gradient
RA_MOVES_GRADIENT := --method gradient --eta 0.5 --metric-every 1
# $(1) solution file, $(2) plant folder, $(3) prerequisites, $(4) solve arguments, $(5) policy
define ra_moves_rule
$(1): $(2)/targets.csv $(3)
	$$(DCMIK) solve $(4) --targets $(2)/targets.csv $$(RA_MODE_tight) --plant-policy $(5) --plant $(2)/plant.json --plant-ee-link $(RA_EE) --out $$@
endef
ra_moves = $(if $(filter $(2),$(RA_MOVE_ROWS)),$(foreach p,$(RA_POLICIES),$(eval $(call ra_moves_rule,$(1)/$(2)-moves-$(p).parquet,$(3),$(4),$(5),$(p)))))
ra_moves_files = $(if $(filter $(2),$(RA_MOVE_ROWS)),$(foreach p,$(RA_POLICIES),$(1)/$(2)-moves-$(p).parquet))
$(foreach p,$(RA_PLANTS),$(call ra_moves,$(RA)/$(p),exact-nominal,$(RA)/$(p),,--urdf $(RA_NOMINAL) --ee-link $(RA_EE) --method exact))
$(foreach p,$(RA_PLANTS),$(call ra_moves,$(RA)/$(p),fd,$(RA)/$(p),,--urdf $(RA_NOMINAL) --ee-link $(RA_EE) --method fd))
$(foreach c,$(RA_CASES),$(call ra_moves,$(RA)/$(c),exact-cal,$(call ra_plant_of,$(c)),$(RA)/$(c)/cal.urdf,--urdf $(RA)/$(c)/cal.urdf --ee-link $(RA_EE) --method exact))
$(foreach c,$(RA_CASES),$(foreach r,nominal cal,$(call ra_moves,$(RA)/$(c),res-$(r)-lm,$(call ra_plant_of,$(c)),$(RA)/$(c)/res-$(r).pt,--model $(RA)/$(c)/res-$(r).pt --method lm)))
$(foreach c,$(RA_CASES),$(call ra_moves,$(RA)/$(c),res-cal-gradient,$(call ra_plant_of,$(c)),$(RA)/$(c)/res-cal.pt,--model $(RA)/$(c)/res-cal.pt $(RA_MOVES_GRADIENT)))
RA_MOVES_FILES := $(foreach p,$(RA_PLANTS),$(foreach r,exact-nominal fd,$(call ra_moves_files,$(RA)/$(p),$(r)))) \
	$(foreach c,$(RA_CASES),$(foreach r,exact-cal res-nominal-lm res-cal-lm res-cal-gradient,$(call ra_moves_files,$(RA)/$(c),$(r))))

RA_ALL_FILES := $(RA_MOVES_FILES) $(foreach p,$(RA_PLANTS),$(foreach r,$(filter $(RA_PLANT_ROWS),$(RA_ROWS)),$(call ra_files,$(RA)/$(p),$(r)))) \
	$(foreach c,$(RA_CASES),$(foreach r,$(filter-out $(RA_PLANT_ROWS),$(RA_ROWS)),$(call ra_files,$(RA)/$(c),$(r)))) \
	$(foreach c,$(RA_CASES),$(RA)/$(c)/cal.urdf)
RA_SETTINGS = $(RA_TARGETS) targets, cases $(RA_CASES), rows $(RA_ROWS), modes $(RA_MODES), moves rows $(RA_MOVE_ROWS) with policies $(RA_POLICIES) (default settings), nominal model $(RA_EPOCHS) epochs, fine-tuned $(RA_FT_EPOCHS), measurements-only $(RA_MEASURED_EPOCHS), residual $(RA_RES_TRAIN), $(RA_ITERATIONS) iterations and $(RA_RESTARTS) lazy restarts

$(RA_REPORT)/README.md: $(RA_ALL_FILES) pipelines/realarm.py
	$(RA_PY) report --dir $(RA) --cases $(RA_CASES) --settings "$(RA_SETTINGS)" --out $(RA_REPORT)

# the moves tables alone (both plant policies, default settings), without the other rows' models and solves
RA_MOVES_SETTINGS = $(RA_TARGETS) targets, cases $(RA_CASES), rows $(RA_MOVE_ROWS), policies $(RA_POLICIES), residual $(RA_RES_TRAIN)
.PHONY: realarm-moves
realarm-moves: $(RA_REPORT)/moves.md
	@echo "realarm moves report: $(RA_REPORT)/moves.md"

$(RA_REPORT)/moves.md: $(RA_MOVES_FILES) pipelines/realarm.py
	$(RA_PY) report --moves-only --dir $(RA) --cases $(RA_CASES) --settings "$(RA_MOVES_SETTINGS)" --out $(RA_REPORT)

# --- calibrate, then learn the rest (reports/realarm/learning.md, pipelines/learning_study.py): for every plant
# (all: make realarm's; payload: a tip payload, coupled transmission, per-joint compliance, terms outside the
# fit), design (planned: dcmik plan-poses; random) and size, the default commands (calibrate --out geo.urdf,
# calibrate --out cal.json, gen-data --measurements, train --prior cal.json) judged open loop on 200 unseen
# joint vectors; then planned 100 plus the moves solve --measurements-out logged, refitted on every file; and
# random 1000 measured without noise (floor: what is left is the models' error, not the tracker's).
# Every step is a file under out/learn/ (a rerun skips what is done). Smaller: RL_SIZES="100 500".
RL := out/learn
RL_PLANTS ?= all payload
RL_SIZES ?= 50 100 300 500 1000 3000
RL_DESIGNS ?= planned random
RL_PY := $(BIN)/python -m pipelines.learning_study --out-dir $(RL)

.PHONY: realarm-learning
realarm-learning: $(STAMP)
	$(foreach p,$(RL_PLANTS),$(RL_PY) cells --plant $(p) --sizes $(RL_SIZES) --designs $(RL_DESIGNS) && $(RL_PY) moves --plant $(p) && $(RL_PY) floor --plant $(p) && ) true
	$(RL_PY) report --out $(RA_REPORT)/learning.md --command "make realarm-learning RL_PLANTS='$(RL_PLANTS)' RL_SIZES='$(RL_SIZES)' RL_DESIGNS='$(RL_DESIGNS)'"
	@echo "realarm learning report: $(RA_REPORT)/learning.md"
