# `make bench`: dcmik's IK solvers against roboticstoolbox, pinocchio, pytorch_kinematics and PyBullet on
# the Franka Panda and the UR5, and on the 40-joint chain, single-call latency, training throughput and
# scaling (pipelines/bench.py). Writes reports/bench/bench.json
# and reports/bench/README.md; under ten minutes on two CPU cores including the Panda model it trains for
# dcmik's learned solvers, cached in out/bench/ (a rerun skips it). The 40-joint learned rows need the
# curriculum models chain5 -> 10 -> 20 -> 40 (a long first run, hours on two cores; cached the same way,
# so a rerun never retrains). Nothing downloads at run time.
BENCH := out/bench
BENCH_REPORT := reports/bench
BENCH_SAMPLES ?= 20000
BENCH_PANDA_EPOCHS ?= 100
BENCH_CHAIN_EPOCHS ?= 40
BENCH_ARGS ?=

.PHONY: bench bench-models

bench: $(BENCH_REPORT)/bench.json
	@echo
	@echo "bench report: $(BENCH_REPORT)/README.md  (raw numbers: $(BENCH_REPORT)/bench.json)"

bench-models: $(BENCH)/panda-model.pt $(BENCH)/chain40-model.pt

$(BENCH)/panda-data.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples $(BENCH_SAMPLES) --seed 0 --out $@

# train_model (top Makefile): trains to a scratch name, so an interrupted run never looks done.
$(BENCH)/panda-model.pt: $(BENCH)/panda-data.parquet
	$(call train_model,$@,--data $< --epochs $(BENCH_PANDA_EPOCHS) --seed 0)

# The curriculum for the 40-joint chain (the paper's, shortened): chain5 from scratch, then each longer
# chain continues from the previous model (--init-from) with the first two learning-rate stages skipped.
$(BENCH)/chain%-data.parquet: $(STAMP)
	$(DCMIK) gen-data --chain $* --samples $(BENCH_SAMPLES) --seed 0 --out $@

$(BENCH)/chain5-model.pt: $(BENCH)/chain5-data.parquet
	$(call train_model,$@,--data $< --epochs $(BENCH_CHAIN_EPOCHS) --seed 0)

$(BENCH)/chain10-model.pt: $(BENCH)/chain10-data.parquet $(BENCH)/chain5-model.pt
	$(call train_model,$@,--data $< --epochs $(BENCH_CHAIN_EPOCHS) --seed 0 --init-from $(BENCH)/chain5-model.pt --skip-stages 2)

$(BENCH)/chain20-model.pt: $(BENCH)/chain20-data.parquet $(BENCH)/chain10-model.pt
	$(call train_model,$@,--data $< --epochs $(BENCH_CHAIN_EPOCHS) --seed 0 --init-from $(BENCH)/chain10-model.pt --skip-stages 2)

$(BENCH)/chain40-model.pt: $(BENCH)/chain40-data.parquet $(BENCH)/chain20-model.pt
	$(call train_model,$@,--data $< --epochs $(BENCH_CHAIN_EPOCHS) --seed 0 --init-from $(BENCH)/chain20-model.pt --skip-stages 2)

# the datasets are intermediate files of the models, but keep them (make would delete them otherwise)
.SECONDARY: $(foreach n,5 10 20 40,$(BENCH)/chain$(n)-data.parquet)

$(BENCH_REPORT)/bench.json: $(STAMP) $(BENCH)/panda-model.pt $(BENCH)/chain40-model.pt $(wildcard pipelines/bench*.py)
	$(BIN)/python -m pipelines.bench --out $(BENCH_REPORT) --panda-model $(BENCH)/panda-model.pt \
		--chain-model $(BENCH)/chain40-model.pt $(BENCH_ARGS)
