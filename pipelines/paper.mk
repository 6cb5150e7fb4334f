# `make paper`: the paper's experiments. Chains of 5, 10, 20 and 40 universal joints (10 and up
# initialised from the next smaller chain: the paper's curriculum, skipping the two largest learning
# rates), the four-joint crustcrawler4 and Panda. Every step is a file target: a rerun skips what is
# done. PAPER_EPOCHS and PAPER_SCHEDULE trade accuracy for time (the paper: 140 epochs, paper schedule).
PAPER := out/paper
PAPER_SAMPLES ?= 20000
PAPER_EPOCHS ?= 60
PAPER_SCHEDULE ?= default
PAPER_TARGETS ?= 100
PAPER_ITERATIONS ?= 500
PAPER_RESTARTS ?= 4
PAPER_NOTE ?=
export PAPER_NOTE  # read by the report's recipe from the environment: any quotes in the note stay intact
PAPER_TRAIN = --schedule $(PAPER_SCHEDULE) --epochs $(PAPER_EPOCHS) --seed 0

# Training runs in NPROC processes (torchrun, gloo on CPU; default: the number of cores). The global
# batch stays PAPER_BATCH whatever NPROC is (each process takes PAPER_BATCH / processes rows per
# step), so every NPROC trains the same schedule; the process count is therefore NPROC rounded down
# to a power of two (a divisor of 128). NPROC=1: plain `dcmik train`, no torchrun.
NPROC ?= $(shell nproc)
PAPER_BATCH ?= 128
TRAIN_NPROC = $(shell n=$(NPROC); p=1; while [ $$((p * 2)) -le $$n ] && [ $$(($(PAPER_BATCH) % (p * 2))) -eq 0 ]; do p=$$((p * 2)); done; echo $$p)
TRAIN_BATCH = $(shell echo $$(($(PAPER_BATCH) / $(TRAIN_NPROC))))
DCMIK_TRAIN = $(if $(filter 1,$(TRAIN_NPROC)),$(DCMIK) train,$(BIN)/python -m torch.distributed.run --standalone --nproc-per-node $(TRAIN_NPROC) -m dcmik_cli train)

# train_model (top Makefile) in TRAIN_NPROC processes: a scratch name, renamed when training ends.
define train_model_nproc
	rm -f $(1).partial.pt
	$(DCMIK_TRAIN) --batch-size $(TRAIN_BATCH) --out $(1).partial.pt $(2)
	mv $(1).partial.pt $(1)
endef
PAPER_ARMS := chain5 chain10 chain20 chain40 crustcrawler4 panda
PAPER_MODELS := $(PAPER_ARMS:%=$(PAPER)/%.pt)

paper: reports/paper/README.md

$(PAPER)/chain%.parquet: $(STAMP)
	$(DCMIK) gen-data --chain $* --samples $(PAPER_SAMPLES) --seed 0 --out $@
$(PAPER)/crustcrawler4.parquet: $(STAMP) data/arms/crustcrawler4.urdf
	$(DCMIK) gen-data --urdf data/arms/crustcrawler4.urdf --samples $(PAPER_SAMPLES) --seed 0 --out $@
$(PAPER)/panda.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples $(PAPER_SAMPLES) --seed 0 --out $@

$(PAPER)/chain5.pt: $(PAPER)/chain5.parquet
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $<)
$(PAPER)/chain10.pt: $(PAPER)/chain10.parquet $(PAPER)/chain5.pt
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $< --init-from $(PAPER)/chain5.pt --skip-stages 2)
$(PAPER)/chain20.pt: $(PAPER)/chain20.parquet $(PAPER)/chain10.pt
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $< --init-from $(PAPER)/chain10.pt --skip-stages 2)
$(PAPER)/chain40.pt: $(PAPER)/chain40.parquet $(PAPER)/chain20.pt
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $< --init-from $(PAPER)/chain20.pt --skip-stages 2)
$(PAPER)/crustcrawler4.pt: $(PAPER)/crustcrawler4.parquet
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $< --blocks 20)
$(PAPER)/panda.pt: $(PAPER)/panda.parquet
	$(call train_model_nproc,$@,$(PAPER_TRAIN) --data $<)

$(PAPER)/eval/report.md: $(PAPER_MODELS)
	$(DCMIK) eval $(PAPER_MODELS:%=--model %) --out $(PAPER)/eval --targets $(PAPER_TARGETS) --iterations $(PAPER_ITERATIONS)

# The same targets again with random restarts: what a user of the tool would run on a hard arm.
$(PAPER)/eval-restarts/report.md: $(PAPER_MODELS)
	$(DCMIK) eval $(PAPER_MODELS:%=--model %) --out $(PAPER)/eval-restarts --targets $(PAPER_TARGETS) \
		--iterations $(PAPER_ITERATIONS) --restarts $(PAPER_RESTARTS) --no-conditions

reports/paper/README.md: $(PAPER)/eval/report.md $(PAPER)/eval-restarts/report.md pipelines/paper_report.py
	$(BIN)/python -m pipelines.paper_report --eval $(PAPER)/eval --restarts-eval $(PAPER)/eval-restarts --out reports/paper \
		--command "make paper PAPER_EPOCHS=$(PAPER_EPOCHS) PAPER_SCHEDULE=$(PAPER_SCHEDULE) PAPER_SAMPLES=$(PAPER_SAMPLES)" \
		--note "$$PAPER_NOTE"
