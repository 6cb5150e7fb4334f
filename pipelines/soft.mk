# `make soft`: soft continuum arms (a tendon-driven Cosserat rod, no URDF) learned from samples. For every
# arm of SOFT_ARMS (specs in data/soft/): training, held-out and target data from the rod's equilibrium
# (gen-data --soft); the DCM (a long arm with a curriculum over segments: a DCM of its first
# SOFT_PREFIX_<arm> segments, its output normalisation refitted to the whole arm, then --init-from it on the
# whole arm; and the same DCM from scratch for comparison); the residual DCM over PCC (train --prior
# SPEC.json); the open-loop tip error of PCC and the models on the held-out samples; position targets solved
# at 1 mm with the rod as the plant, both plant policies, each model and fd; the figures and
# reports/soft/README.md. Every step is a file under out/soft/: a rerun skips what is done whatever the
# knobs say, so a smaller run goes to folders of its own:
# make soft SOFT=out/soft-small SOFT_REPORT=reports/soft-small SOFT_SAMPLES=5000 SOFT_EPOCHS=20 SOFT_RES_EPOCHS=20 SOFT_TARGETS=50
SOFT ?= out/soft
SOFT_REPORT ?= reports/soft
SOFT_PY := $(BIN)/python -m pipelines.soft_report
SOFT_ARMS ?= tendon3 trunk10
SOFT_SAMPLES ?= 20000
SOFT_HELD ?= 2000
SOFT_TARGETS ?= 200
SOFT_EPOCHS ?= 100
SOFT_RES_EPOCHS ?= 100
SOFT_PREFIX_EPOCHS ?= 60
# the curriculum: segments of the first stage per arm (none: the DCM is trained on the whole arm at once)
SOFT_PREFIX_trunk10 ?= 5
# the solver of the models' rows (the paper's gradient by default) and its settings; fd has its own
SOFT_SOLVE ?= --method gradient
SOFT_POLICIES ?= model-first per-step
SOFT_LOOP := --position-only --pos-tol-m 0.001 --seed 1

# gen-data's summary table (rows, seconds) goes to a log beside the file; the report reads it
# $(1) output, $(2) spec, $(3) samples, $(4) seed
define soft_gen
	mkdir -p $(dir $(1))
	set -o pipefail; $(DCMIK) gen-data --soft $(2) --samples $(3) --seed $(4) --out $(1) 2>&1 | tee $(1).log
endef

# --- per arm: $(1) the arm's name
define soft_arm
$(SOFT)/$(1)/train.parquet: data/soft/$(1).json $(STAMP)
	$$(call soft_gen,$$@,$$<,$$(SOFT_SAMPLES),0)

$(SOFT)/$(1)/held.parquet: data/soft/$(1).json $(STAMP)
	$$(call soft_gen,$$@,$$<,$$(SOFT_HELD),1)

$(SOFT)/$(1)/targets.parquet: data/soft/$(1).json $(STAMP)
	$$(call soft_gen,$$@,$$<,$$(SOFT_TARGETS),2)

$(SOFT)/$(1)/res.pt: $(SOFT)/$(1)/train.parquet
	$$(call train_model,$$@,--data $$< --prior data/soft/$(1).json --epochs $$(SOFT_RES_EPOCHS) --seed 0)

$(SOFT)/$(1)/openloop.json: $(SOFT)/$(1)/held.parquet $(SOFT)/$(1)/dcm.pt $(SOFT)/$(1)/res.pt $(if $(SOFT_PREFIX_$(1)),$(SOFT)/$(1)/scratch-dcm.pt) pipelines/soft_report.py
	$$(SOFT_PY) openloop data/soft/$(1).json $$< --model dcm=$(SOFT)/$(1)/dcm.pt --model res=$(SOFT)/$(1)/res.pt $(if $(SOFT_PREFIX_$(1)),--model scratch=$(SOFT)/$(1)/scratch-dcm.pt) --out $$@

$(SOFT)/$(1)/loop-fd.parquet: $(SOFT)/$(1)/targets.parquet $(SOFT)/$(1)/held.parquet
	$$(DCMIK) solve --method fd --data $(SOFT)/$(1)/held.parquet --targets $$< --plant data/soft/$(1).json $$(SOFT_LOOP) --out $$@

$(SOFT_REPORT)/$(1)-reach.png: $(SOFT)/$(1)/loop-dcm-model-first.parquet pipelines/soft_report.py
	$$(SOFT_PY) figure data/soft/$(1).json $$< --targets 4 --out $$@
endef

# the DCM: from scratch, or from the DCM of the arm's first K segments (the curriculum)
define soft_dcm_plain
$(SOFT)/$(1)/dcm.pt: $(SOFT)/$(1)/train.parquet
	$$(call train_model,$$@,--data $$< --epochs $$(SOFT_EPOCHS) --seed 0)
endef
define soft_dcm_curriculum
$(SOFT)/$(1)/prefix.json: data/soft/$(1).json
	$$(SOFT_PY) prefix $$< $(2) --out $$@

$(SOFT)/$(1)/prefix-train.parquet: $(SOFT)/$(1)/prefix.json $(STAMP)
	$$(call soft_gen,$$@,$$<,$$(SOFT_SAMPLES),0)

$(SOFT)/$(1)/prefix-dcm.pt: $(SOFT)/$(1)/prefix-train.parquet
	$$(call train_model,$$@,--data $$< --epochs $$(SOFT_PREFIX_EPOCHS) --seed 0)

# the hand-over: the prefix DCM's output normalisation refitted to the whole arm's tips (soft_report.py refit)
$(SOFT)/$(1)/prefix-init.pt: $(SOFT)/$(1)/prefix-dcm.pt $(SOFT)/$(1)/train.parquet
	$$(SOFT_PY) refit $$^ --out $$@

$(SOFT)/$(1)/dcm.pt: $(SOFT)/$(1)/train.parquet $(SOFT)/$(1)/prefix-init.pt
	$$(call train_model,$$@,--data $$< --init-from $(SOFT)/$(1)/prefix-init.pt --epochs $$(SOFT_EPOCHS) --seed 0)

# the control: the same DCM, the same epochs on the whole arm, from scratch (does the curriculum pay?)
$(SOFT)/$(1)/scratch-dcm.pt: $(SOFT)/$(1)/train.parquet
	$$(call train_model,$$@,--data $$< --epochs $$(SOFT_EPOCHS) --seed 0)
endef

# $(1) arm, $(2) model, $(3) policy
define soft_loop
$(SOFT)/$(1)/loop-$(2)-$(3).parquet: $(SOFT)/$(1)/targets.parquet $(SOFT)/$(1)/$(2).pt
	$$(DCMIK) solve --model $(SOFT)/$(1)/$(2).pt --targets $$< --plant data/soft/$(1).json --plant-policy $(3) $$(SOFT_SOLVE) $$(SOFT_LOOP) --out $$@
endef

$(foreach a,$(SOFT_ARMS),$(eval $(call soft_arm,$(a))))
$(foreach a,$(SOFT_ARMS),$(eval $(if $(SOFT_PREFIX_$(a)),$(call soft_dcm_curriculum,$(a),$(SOFT_PREFIX_$(a))),$(call soft_dcm_plain,$(a)))))
$(foreach a,$(SOFT_ARMS),$(foreach m,dcm res,$(foreach p,$(SOFT_POLICIES),$(eval $(call soft_loop,$(a),$(m),$(p))))))

SOFT_MODELS = $(foreach a,$(SOFT_ARMS),$(if $(SOFT_PREFIX_$(a)),$(SOFT)/$(a)/prefix-dcm.pt $(SOFT)/$(a)/scratch-dcm.pt) $(SOFT)/$(a)/dcm.pt $(SOFT)/$(a)/res.pt)
SOFT_FILES = $(foreach a,$(SOFT_ARMS),$(SOFT)/$(a)/openloop.json $(SOFT)/$(a)/loop-fd.parquet \
	$(foreach m,dcm res,$(foreach p,$(SOFT_POLICIES),$(SOFT)/$(a)/loop-$(m)-$(p).parquet)) $(SOFT_REPORT)/$(a)-reach.png)
SOFT_SETTINGS = arms $(SOFT_ARMS); $(SOFT_SAMPLES) training samples (seed 0), $(SOFT_HELD) held-out (seed 1), \
	$(SOFT_TARGETS) targets (seed 2) per arm; DCM $(SOFT_EPOCHS) epochs, residual over PCC $(SOFT_RES_EPOCHS), \
	curriculum $(foreach a,$(SOFT_ARMS),$(if $(SOFT_PREFIX_$(a)),$(a): first $(SOFT_PREFIX_$(a)) segments $(SOFT_PREFIX_EPOCHS) epochs)); \
	models solved with $(SOFT_SOLVE), policies $(SOFT_POLICIES); every solve $(SOFT_LOOP)

# the commands of one arm's rules (ARM: the arm's name), "|" between them, listed in the report
SOFT_COMMANDS = dcmik gen-data --soft data/soft/ARM.json --samples $(SOFT_SAMPLES) --seed 0 --out train.parquet (held-out: --samples $(SOFT_HELD) --seed 1; targets: --samples $(SOFT_TARGETS) --seed 2) \
	| python -m pipelines.soft_report prefix data/soft/ARM.json K --out prefix.json; dcmik gen-data --soft prefix.json --samples $(SOFT_SAMPLES) --seed 0; dcmik train --data prefix-train.parquet --epochs $(SOFT_PREFIX_EPOCHS) --seed 0 --out prefix-dcm.pt; python -m pipelines.soft_report refit prefix-dcm.pt train.parquet --out prefix-init.pt (the curriculum arms: $(foreach a,$(SOFT_ARMS),$(if $(SOFT_PREFIX_$(a)),$(a) K=$(SOFT_PREFIX_$(a))))) \
	| dcmik train --data train.parquet --epochs $(SOFT_EPOCHS) --seed 0 [--init-from prefix-init.pt] --out dcm.pt \
	| dcmik train --data train.parquet --prior data/soft/ARM.json --epochs $(SOFT_RES_EPOCHS) --seed 0 --out res.pt \
	| python -m pipelines.soft_report openloop data/soft/ARM.json held.parquet --model dcm=dcm.pt --model res=res.pt \
	| dcmik solve --model {dcm,res}.pt --targets targets.parquet --plant data/soft/ARM.json --plant-policy {$(SOFT_POLICIES)} $(SOFT_SOLVE) $(SOFT_LOOP) \
	| dcmik solve --method fd --data held.parquet --targets targets.parquet --plant data/soft/ARM.json $(SOFT_LOOP)

$(SOFT_REPORT)/curves.png: $(SOFT_MODELS) pipelines/soft_report.py
	$(SOFT_PY) curves $(foreach f,$(SOFT_MODELS),--model $(patsubst $(SOFT)/%.pt,%,$(f))=$(f)) --out $@

$(SOFT_REPORT)/README.md: $(SOFT_FILES) $(SOFT_REPORT)/curves.png pipelines/soft_report.py
	$(SOFT_PY) report --dir $(SOFT) --arms $(SOFT_ARMS) --settings "$(SOFT_SETTINGS)" --commands "$(SOFT_COMMANDS)" --out $(SOFT_REPORT)

.PHONY: soft
soft: $(SOFT_REPORT)/README.md
	@echo
	@echo "soft report: $(SOFT_REPORT)/README.md"
