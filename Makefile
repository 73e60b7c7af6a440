# Two commands do all the set-up on a fresh Linux machine:
#   make demo   # venv + install + bundled data -> shards -> tiny CPU training -> export -> eval + GLBs
#   make test   # venv + install + the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# CPU wheel here; on a GPU cluster use e.g. TORCH="torch==2.13.0 --index-url <cuda wheel index>"
TORCH  ?= torch==2.13.0
CONSTRAINTS ?= -c constraints.txt
REAL_DATA ?= ../shared/data/real
DEMO_DATA ?= data/demo
DEMO_STEPS ?= 300
DEMO_CLIPS ?= 120

.PHONY: venv test demo demo-data clean-demo

$(BIN)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q $(CONSTRAINTS) -e '.[dev]'
	touch $@

venv: $(BIN)/.installed

test: venv
	$(BIN)/python -m pytest -q

# real sample files (when present) + procedural clips, 16/32-frame windows, <= 4096 vertices
$(DEMO_DATA)/.done: | venv
	$(BIN)/python -m data_prep $(wildcard $(REAL_DATA)) --synthetic $(DEMO_CLIPS) --synthetic-seed 0 \
	  --windows 16 32 --subsets 4096 -j 2 --out $(DEMO_DATA)
	touch $@

demo-data: $(DEMO_DATA)/.done

demo: venv demo-data
	$(BIN)/python -m amm_lightning.train +experiment=vae_tiny trainer.max_steps=$(DEMO_STEPS) export=true
	$(BIN)/python -m amm_lightning.evaluate --bundle exports/vae_tiny --shards $(DEMO_DATA)/DM_4096v_16f_test \
	  --json exports/vae_tiny/eval_DM_4096v_16f_test.json --write-glb exports/vae_tiny/glb --num-glb 2

clean-demo:
	rm -rf $(DEMO_DATA) runs/vae_tiny exports/vae_tiny
