# `make bench`: dcmik's IK solvers against pytorch_kinematics and PyBullet on the Franka Panda and the
# 40-joint chain, training throughput and scaling (pipelines/bench.py). Writes reports/bench/bench.json
# and reports/bench/README.md; under ten minutes on two CPU cores including the Panda model it trains for
# dcmik's learned solvers, cached in out/bench/ (a rerun skips it). Nothing downloads at run time.
BENCH := out/bench
BENCH_REPORT := reports/bench
BENCH_SAMPLES ?= 20000
BENCH_PANDA_EPOCHS ?= 30
BENCH_ARGS ?=

.PHONY: bench bench-models

bench: $(BENCH_REPORT)/bench.json
	@echo
	@echo "bench report: $(BENCH_REPORT)/README.md  (raw numbers: $(BENCH_REPORT)/bench.json)"

bench-models: $(BENCH)/panda-model.pt

$(BENCH)/panda-data.parquet: $(STAMP)
	$(DCMIK) gen-data --urdf franka_panda/panda.urdf --ee-link panda_hand --samples $(BENCH_SAMPLES) --seed 0 --out $@

# train_model (top Makefile): trains to a scratch name, so an interrupted run never looks done.
$(BENCH)/panda-model.pt: $(BENCH)/panda-data.parquet
	$(call train_model,$@,--data $< --epochs $(BENCH_PANDA_EPOCHS) --seed 0)

# The 40-joint chain runs dcmik's exact solver and pytorch_kinematics only (bench.py says why); pass
# BENCH_ARGS="--chain-model MODEL.pt" to add the learned solvers with a model of your own.
# pytorch_kinematics comes with the `test` extra that `make setup` installs.
$(BENCH_REPORT)/bench.json: $(STAMP) $(BENCH)/panda-model.pt $(wildcard pipelines/bench*.py)
	$(BIN)/python -m pipelines.bench --out $(BENCH_REPORT) --panda-model $(BENCH)/panda-model.pt $(BENCH_ARGS)
