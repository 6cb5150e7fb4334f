# `make demo`: the 5-joint chain from gen-data to eval, small enough for two CPU cores.
DEMO := out/demo

demo: $(DEMO)/data.parquet
	@echo "demo dataset: $(DEMO)/data.parquet"

$(DEMO)/data.parquet: $(STAMP)
	$(DCMIK) gen-data --chain 5 --samples 20000 --seed 0 --out $@
