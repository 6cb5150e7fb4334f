# `make demo`: the 5-joint chain from gen-data through train and solve to eval, in minutes on two
# CPU cores. Ends with the report's path and the summary table.
DEMO := out/demo
DEMO_EPOCHS ?= 60

demo: $(DEMO)/eval/report.md
	@echo
	@echo "demo report: $(DEMO)/eval/report.md  (figures: $(DEMO)/eval/convergence.png, $(DEMO)/eval/arm.png)"

$(DEMO)/data.parquet: $(STAMP)
	$(DCMIK) gen-data --chain 5 --samples 20000 --seed 0 --out $@

$(DEMO)/model.pt: $(DEMO)/data.parquet
	$(call train_model,$@,--data $< --epochs $(DEMO_EPOCHS) --seed 0)

$(DEMO)/solution.parquet: $(DEMO)/model.pt
	$(DCMIK) solve --model $< --random 100 --seed 1 --iterations 300 --restarts 2 --out $@

$(DEMO)/eval/report.md: $(DEMO)/model.pt $(DEMO)/solution.parquet
	$(DCMIK) eval --model $< --out $(DEMO)/eval --targets 100 --iterations 300
