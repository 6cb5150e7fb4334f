# `make paper-cells`: the paper's claims about its cell, tested. DCM, LSTM and RNN of the
# paper's width (two layers of 24 blocks x 3 cells; 20 blocks on crustcrawler4, as in `make paper`)
# on every arm of CELLS_ARMS, the same CELLS_EPOCHS for every cell, chains of 10 joints and more
# initialised from the next smaller chain of the same cell (the paper's curriculum). Each arm's three
# models are evaluated together (`dcmik eval` keys them by model file) with `gradient` and `lm`, from
# one start and with CELLS_RESTARTS random restarts; pipelines/cells_report.py writes the tables and
# figures into reports/paper/ and a section of reports/paper/README.md.
#
# `mlp` (the feed-forward baseline, the joints as one vector) may join CELLS_CELLS; run,
# in its own folder so the DCM/LSTM/RNN run's stays, with the Panda (an arm of its own here):
#   make paper-cells CELLS=out/recurrence CELLS_CELLS="dcm mlp" \
#       CELLS_ARMS="chain5 crustcrawler4 panda chain10 chain20 chain40"
# its width is `--width auto` (the default): the parameter count of the arm's DCM (the same --blocks) matched;
# it takes no curriculum (a fixed joint count), so every chain's mlp trains from scratch, the same epochs.
#
# The full run (the default variables) takes hours on two cores; a reduced one, for example
#   make paper-cells CELLS_ARMS="chain5 crustcrawler4" CELLS_EPOCHS=20 CELLS_TARGETS=100
# says what it ran in the section it writes.
#
# `make paper-curriculum` (chain 20 and 40 from scratch against initialised from the next smaller
# chain, the same total epochs) and `make paper-schedule` (the paper's SGD schedule against the
# default at CURRICULUM/SCHEDULE epochs) are the other two experiments, written the same
# way; their sections go into the same README.
# CELLS: the run's folder (dcm-against-mlp run keeps its own, so the DCM/LSTM/RNN table's stays)
CELLS ?= out/cells
CURRICULUM := out/curriculum
SCHEDULE := out/schedule
CELLS_SAMPLES ?= 20000
CELLS_EPOCHS ?= 60
CELLS_SCHEDULE ?= default
CELLS_TARGETS ?= 100
CELLS_ITERATIONS ?= 500
CELLS_RESTARTS ?= 4
CELLS_METHODS ?= gradient,lm
CELLS_CELLS ?= dcm lstm rnn
CELLS_ARMS ?= chain5 chain10 chain20 chain40 crustcrawler4
# the RNN once more on chain5 at a tenth of the default peak learning rate: whether it fails for its cell
# or for a learning rate tuned for the gated cells
CELLS_RNN_LR ?= 3e-3
CELLS_TRAIN = --schedule $(CELLS_SCHEDULE) --epochs $(CELLS_EPOCHS) --seed 0
CELLS_EVAL = --targets $(CELLS_TARGETS) --iterations $(CELLS_ITERATIONS) --methods $(CELLS_METHODS) --seed 0
# the arms of `make paper`'s data, under this pipeline's own folder so the two never share a stale file
CELLS_URDF_crustcrawler4 := data/arms/crustcrawler4.urdf
CELLS_WIDTH_crustcrawler4 := --blocks 20
# curriculum: each chain starts from the next smaller one (chain5 from scratch)
CELLS_PREV_chain10 := chain5
CELLS_PREV_chain20 := chain10
CELLS_PREV_chain40 := chain20

.PHONY: paper-cells paper-curriculum paper-schedule

$(CELLS)/data/chain%.parquet: $(STAMP)
	$(DCMIK) gen-data --chain $* --samples $(CELLS_SAMPLES) --seed 0 --out $@
$(CELLS)/data/crustcrawler4.parquet: $(STAMP) $(CELLS_URDF_crustcrawler4)
	$(DCMIK) gen-data --urdf $(CELLS_URDF_crustcrawler4) --samples $(CELLS_SAMPLES) --seed 0 --out $@
# the Panda as in `make paper` and `make bench` (not in the default CELLS_ARMS)
$(CELLS)/data/panda.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples $(CELLS_SAMPLES) --seed 0 --out $@

# The MLP's peak learning rate and depth (empty: the schedule's default 3e-2, tuned for the gated cells,
# and `--depth`'s 2), and the check that chose them: the chain5 MLP trained at the rates of
# CELLS_MLP_LR_CHECK (depth 2) and at the depths of CELLS_MLP_DEPTH_CHECK (at CELLS_MLP_LR), the same
# epochs, data and seed, on each arm of CELLS_MLP_CHECK_ARMS; the report sets them side by side ('s
# run: 3e-3 and 4 were best on chain5)
CELLS_MLP_LR ?= 3e-3
CELLS_MLP_DEPTH ?= 4
CELLS_MLP_LR_CHECK ?= 3e-2 3e-3 1e-3
CELLS_MLP_DEPTH_CHECK ?= 3 4
# $(1): arm, $(2): cell. One model per (arm, cell); the curriculum's parent is the same cell's model
# (none for a feed-forward cell: CELLS_NO_CURRICULUM).
CELLS_NO_CURRICULUM := mlp
cells_prev = $(if $(filter $(2),$(CELLS_NO_CURRICULUM)),,$(CELLS_PREV_$(1)))
define cells_model
$(CELLS)/$(1)-$(2).pt: $(CELLS)/data/$(1).parquet $(if $(call cells_prev,$(1),$(2)),$(CELLS)/$(call cells_prev,$(1),$(2))-$(2).pt)
	$$(call train_model,$$@,$(CELLS_TRAIN) --cell $(2) --data $$< $(CELLS_WIDTH_$(1)) \
		$(if $(call cells_prev,$(1),$(2)),--init-from $(CELLS)/$(call cells_prev,$(1),$(2))-$(2).pt --skip-stages 2) \
		$(if $(filter mlp,$(2)),$(if $(CELLS_MLP_LR),--lr $(CELLS_MLP_LR)) $(if $(CELLS_MLP_DEPTH),--depth $(CELLS_MLP_DEPTH))))
endef
$(foreach arm,chain5 chain10 chain20 chain40 crustcrawler4 panda,\
	$(foreach cell,dcm lstm rnn mlp,$(eval $(call cells_model,$(arm),$(cell)))))

# CELLS_CELLS_<arm> (optional) replaces CELLS_CELLS for one arm, e.g. CELLS_CELLS=mlp CELLS_CELLS_panda="dcm mlp":
# the cells retrained on that arm (the report sets the others against an earlier run's table, and says so)
cells_of = $(or $(CELLS_CELLS_$(1)),$(CELLS_CELLS))
# $(1): arm. Its cells evaluated together, from one start (with the difficult conditions) and with restarts.
define cells_eval
$(CELLS)/eval/$(1)/metrics.json: $(patsubst %,$(CELLS)/$(1)-%.pt,$(call cells_of,$(1)))
	$(DCMIK) eval $(patsubst %,--model $(CELLS)/$(1)-%.pt,$(call cells_of,$(1))) --out $(CELLS)/eval/$(1) $(CELLS_EVAL)
$(CELLS)/eval-restarts/$(1)/metrics.json: $(patsubst %,$(CELLS)/$(1)-%.pt,$(call cells_of,$(1)))
	$(DCMIK) eval $(patsubst %,--model $(CELLS)/$(1)-%.pt,$(call cells_of,$(1))) --out $(CELLS)/eval-restarts/$(1) \
		$(CELLS_EVAL) --restarts $(CELLS_RESTARTS) --no-conditions
endef
$(foreach arm,$(CELLS_ARMS),$(eval $(call cells_eval,$(arm))))

CELLS_RESULTS := $(CELLS_ARMS:%=$(CELLS)/eval/%/metrics.json) $(CELLS_ARMS:%=$(CELLS)/eval-restarts/%/metrics.json)
# the section of reports/paper/README.md it writes: with mlp among the cells, "Does recurrence
# pay?" (the DCM against the MLP; an arm without a DCM of its own takes the cells section's DCM row),
# otherwise the DCM/LSTM/RNN one
CELLS_SECTION ?= $(if $(filter mlp,$(CELLS_CELLS)),recurrence,cells)
CELLS_COMMAND = $(strip make paper-cells $(if $(filter-out out/cells,$(CELLS)),CELLS=$(CELLS) )CELLS_ARMS="$(CELLS_ARMS)" \
	CELLS_CELLS="$(CELLS_CELLS)" $(foreach a,$(CELLS_ARMS),$(if $(CELLS_CELLS_$(a)),CELLS_CELLS_$(a)="$(CELLS_CELLS_$(a))" ))\
	CELLS_EPOCHS=$(CELLS_EPOCHS) CELLS_SAMPLES=$(CELLS_SAMPLES) CELLS_TARGETS=$(CELLS_TARGETS) \
	CELLS_ITERATIONS=$(CELLS_ITERATIONS) CELLS_RESTARTS=$(CELLS_RESTARTS) $(if $(CELLS_MLP_LR),CELLS_MLP_LR=$(CELLS_MLP_LR)) \
	$(if $(CELLS_MLP_DEPTH),CELLS_MLP_DEPTH=$(CELLS_MLP_DEPTH)))
# the RNN's learning-rate check belongs to the runs that train the RNN, the MLP's to those of the MLP
CELLS_RNN_LR_MODEL = $(if $(filter rnn,$(CELLS_CELLS)),$(CELLS)/chain5-rnn-lr.pt)
CELLS_MLP_CHECK_ARMS ?= chain5 chain10
CELLS_MLP_LR_MODELS = $(if $(filter mlp,$(CELLS_CELLS)),$(foreach a,$(CELLS_MLP_CHECK_ARMS),\
	$(CELLS_MLP_LR_CHECK:%=$(CELLS)/lr/$(a)-mlp-lr%.pt) \
	$(CELLS_MLP_DEPTH_CHECK:%=$(CELLS)/lr/$(a)-mlp-depth%$(if $(CELLS_MLP_LR),-lr$(CELLS_MLP_LR)).pt)))

define cells_mlp_check
$(CELLS)/lr/$(1)-mlp-lr%.pt: $(CELLS)/data/$(1).parquet
	$$(call train_model,$$@,$(CELLS_TRAIN) --cell mlp --lr $$* --data $$< $(CELLS_WIDTH_$(1)))
$(CELLS)/lr/$(1)-mlp-depth%$(if $(CELLS_MLP_LR),-lr$(CELLS_MLP_LR)).pt: $(CELLS)/data/$(1).parquet
	$$(call train_model,$$@,$(CELLS_TRAIN) --cell mlp --depth $$* $(if $(CELLS_MLP_LR),--lr $(CELLS_MLP_LR)) \
		--data $$< $(CELLS_WIDTH_$(1)))
endef
$(foreach a,$(CELLS_MLP_CHECK_ARMS),$(eval $(call cells_mlp_check,$(a))))

$(CELLS)/chain5-rnn-lr.pt: $(CELLS)/data/chain5.parquet
	$(call train_model,$@,$(CELLS_TRAIN) --cell rnn --lr $(CELLS_RNN_LR) --data $<)

paper-cells: $(CELLS_RESULTS) $(CELLS_RNN_LR_MODEL) $(CELLS_MLP_LR_MODELS) pipelines/cells_report.py
	$(BIN)/python -m pipelines.cells_report cells --section $(CELLS_SECTION) --root $(CELLS) --arms $(CELLS_ARMS) \
		--cells $(CELLS_CELLS) --out reports/paper --epochs $(CELLS_EPOCHS) --samples $(CELLS_SAMPLES) \
		--command '$(CELLS_COMMAND)' $(if $(CELLS_RNN_LR_MODEL),--rnn-lr-model $(CELLS_RNN_LR_MODEL)) \
		$(if $(CELLS_MLP_LR_MODELS),--mlp-lr-models $(CELLS_MLP_LR_MODELS))

# --- curriculum, measured: chain 20 and 40 from scratch against from the next smaller chain ---------
# The initialised chain is the paper's curriculum cut to CURRICULUM_EPOCHS / 2 per stage: chain10 from
# scratch, chain20 from it, chain40 from that chain20; the scratch model of a chain trains as many epochs
# as its initialised one and all its ancestors together (chain20: 2 stages = CURRICULUM_EPOCHS, chain40: 3
# stages = 1.5 x CURRICULUM_EPOCHS). (chain40's parent was a chain20 trained CURRICULUM_EPOCHS / 2 from
# scratch: it had not left the mean's plateau in 30 epochs, so the chain40 it started learned nothing.)
CURRICULUM_EPOCHS ?= 60
CURRICULUM_HALF = $(shell echo $$(( $(CURRICULUM_EPOCHS) / 2 )))
CURRICULUM_CHAINS ?= 20 40
CURRICULUM_TRAIN = --schedule $(CELLS_SCHEDULE) --seed 0
CURRICULUM_STAGES_chain20 := 2
CURRICULUM_STAGES_chain40 := 3

$(CURRICULUM)/chain%-scratch.pt: $(CELLS)/data/chain%.parquet
	$(call train_model,$@,$(CURRICULUM_TRAIN) \
		--epochs $$(( $(CURRICULUM_HALF) * $(CURRICULUM_STAGES_chain$*) )) --data $<)
# the first stage: chain10, CURRICULUM_EPOCHS / 2 from scratch
$(CURRICULUM)/parent-chain10.pt: $(CELLS)/data/chain10.parquet
	$(call train_model,$@,$(CURRICULUM_TRAIN) --epochs $(CURRICULUM_HALF) --data $<)
$(CURRICULUM)/chain20-init.pt: $(CELLS)/data/chain20.parquet $(CURRICULUM)/parent-chain10.pt
	$(call train_model,$@,$(CURRICULUM_TRAIN) --epochs $(CURRICULUM_HALF) --data $< \
		--init-from $(CURRICULUM)/parent-chain10.pt --skip-stages 2)
$(CURRICULUM)/chain40-init.pt: $(CELLS)/data/chain40.parquet $(CURRICULUM)/chain20-init.pt
	$(call train_model,$@,$(CURRICULUM_TRAIN) --epochs $(CURRICULUM_HALF) --data $< \
		--init-from $(CURRICULUM)/chain20-init.pt --skip-stages 2)
$(CURRICULUM)/eval/chain%/metrics.json: $(CURRICULUM)/chain%-scratch.pt $(CURRICULUM)/chain%-init.pt
	$(DCMIK) eval --model $(CURRICULUM)/chain$*-scratch.pt --model $(CURRICULUM)/chain$*-init.pt \
		--out $(CURRICULUM)/eval/chain$* $(CELLS_EVAL) --no-conditions

paper-curriculum: $(CURRICULUM_CHAINS:%=$(CURRICULUM)/eval/chain%/metrics.json) pipelines/cells_report.py
	$(BIN)/python -m pipelines.cells_report curriculum --root $(CURRICULUM) --chains $(CURRICULUM_CHAINS) \
		--out reports/paper --epochs $(CURRICULUM_EPOCHS) \
		--command 'make paper-curriculum CURRICULUM_EPOCHS=$(CURRICULUM_EPOCHS) CURRICULUM_CHAINS="$(CURRICULUM_CHAINS)"'

# --- the paper's own schedule (SGD with momentum, seven stages of 20 epochs) against the default ----
SCHEDULE_EPOCHS ?= 140
SCHEDULE_ARMS ?= chain5 chain10 crustcrawler4

define schedule_model
$(SCHEDULE)/$(1)-$(2).pt: $(CELLS)/data/$(1).parquet
	$$(call train_model,$$@,--schedule $(2) --epochs $(SCHEDULE_EPOCHS) --seed 0 --data $$< $(CELLS_WIDTH_$(1)))
endef
$(foreach arm,$(SCHEDULE_ARMS),$(foreach s,paper default,$(eval $(call schedule_model,$(arm),$(s)))))
$(SCHEDULE)/eval/%/metrics.json: $(SCHEDULE)/%-paper.pt $(SCHEDULE)/%-default.pt
	$(DCMIK) eval --model $(SCHEDULE)/$*-paper.pt --model $(SCHEDULE)/$*-default.pt --out $(SCHEDULE)/eval/$* \
		$(CELLS_EVAL) --no-conditions

paper-schedule: $(SCHEDULE_ARMS:%=$(SCHEDULE)/eval/%/metrics.json) pipelines/cells_report.py
	$(BIN)/python -m pipelines.cells_report schedule --root $(SCHEDULE) --arms $(SCHEDULE_ARMS) \
		--out reports/paper --epochs $(SCHEDULE_EPOCHS) \
		--command 'make paper-schedule SCHEDULE_EPOCHS=$(SCHEDULE_EPOCHS) SCHEDULE_ARMS="$(SCHEDULE_ARMS)"'

# pattern-made models and datasets are the experiments' data, not intermediates for make to delete
.SECONDARY: $(foreach n,5 10 20 40,$(CELLS)/data/chain$(n).parquet) \
	$(CURRICULUM_CHAINS:%=$(CURRICULUM)/chain%-scratch.pt) $(CURRICULUM_CHAINS:%=$(CURRICULUM)/chain%-init.pt) \
	$(CURRICULUM)/parent-chain10.pt $(CURRICULUM)/parent-chain20.pt
