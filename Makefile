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
DEMO_STEPS ?= 800
DEMO_CLIPS ?= 120
# the VAE trains on more shapes than the procedural seven: the procedural motions on the first
# frame of each real animated file (never on static/, whose meshes the ladder keeps unseen)
DEMO_MESHES ?= $(wildcard $(REAL_DATA)/*.glb $(REAL_DATA)/*.gltf $(REAL_DATA)/*/*.gltf)
DEMO_MESH_CLIPS ?= 12
# procedural rest poses scaled per axis by up to e^+-this before their motion (0: the plain shapes)
DEMO_STRETCH ?= 0
# procedural clips in their shapes' own frame (a sway goes along x): the generator learns which
# way a word moves; the VAE turns them to random headings itself (vae_demo: data.heading_augment)
DEMO_ORIENTATION ?= fixed

.PHONY: venv test demo demo-data clean-demo

$(BIN)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q $(CONSTRAINTS) -e '.[dev]'
	touch $@

venv: $(BIN)/.installed

# two pytest workers (pytest-xdist), one thread each (tests/conftest.py), a test file per worker at a
# time (its session fixtures are built once); TEST_WORKERS=0 runs the suite in one process
TEST_WORKERS ?= 2
test: venv
	$(BIN)/python -m pytest -q $(if $(filter-out 0,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile) --durations=25

# real sample files (when present) + procedural clips, 16/32-frame windows, <= 4096 vertices
$(DEMO_DATA)/.done: | venv
	$(call say,1/7,"prepare the bundled data -> $(DEMO_DATA)")
	$(BIN)/python -m data_prep $(wildcard $(REAL_DATA)) --synthetic $(DEMO_CLIPS) --synthetic-seed 0 --synthetic-stretch $(DEMO_STRETCH) --synthetic-orientation $(DEMO_ORIENTATION) \
	  $(if $(DEMO_MESHES),--synthetic-meshes $(DEMO_MESHES) --synthetic-mesh-clips $(DEMO_MESH_CLIPS)) \
	  --windows 16 32 --subsets 4096 -j 2 --out $(DEMO_DATA)
	touch $@

demo-data: $(DEMO_DATA)/.done

# The full demo, one stage per stamp file: a re-run skips the stages that finished.
# data -> tiny VAE (train, export, eval) -> cached latents -> tiny SGTT (train, export) -> samples
VAE_BUNDLE  ?= exports/vae_tiny
SGTT_BUNDLE ?= exports/sgtt_tiny
LATENTS     ?= data/latents/demo
SAMPLES     ?= exports/samples
SGTT_STEPS  ?= 1000
SAMPLE_STEPS ?= 32
DEMO_PROMPTS ?= --prompt "it jumps up and down" --prompt "it spins around"
# the icosphere written when the bundled static mesh is absent
DEMO_MESH_FALLBACK ?= data/demo_mesh.obj
DEMO_MESH   ?= $(firstword $(wildcard $(REAL_DATA)/static/alien.glb) $(DEMO_MESH_FALLBACK))
# extra Hydra overrides for the two training stages (tests: e.g. trainer.limit_val_batches=0)
VAE_ARGS    ?=
SGTT_ARGS   ?=
# a bundle is exported to paths.export_dir/task_name: both derived from the bundle variable
bundle_args = paths.export_dir=$(patsubst %/,%,$(dir $(1))) task_name=$(notdir $(1))
say = @printf '\n\033[1m[demo %s] %s\033[0m\n' $(1) $(2)

$(VAE_BUNDLE)/.done: $(DEMO_DATA)/.done
	$(call say,2/7,"train the tiny VAE ($(DEMO_STEPS) steps) and export $(VAE_BUNDLE)")
	$(BIN)/python -m amm_lightning.train +experiment=vae_demo trainer.max_steps=$(DEMO_STEPS) export=true export_overwrite=true \
	  data.data_dir=$(DEMO_DATA) $(call bundle_args,$(VAE_BUNDLE)) $(VAE_ARGS)
	touch $@

$(VAE_BUNDLE)/eval_DM_4096v_16f_test.json: $(VAE_BUNDLE)/.done
	$(call say,3/7,"evaluate the VAE on the test split (AVE next to the static baseline) + GLBs + previews")
	$(BIN)/python -m amm_lightning.evaluate --bundle $(VAE_BUNDLE) --shards $(DEMO_DATA)/DM_4096v_16f_test \
	  --json $@.tmp --write-glb $(VAE_BUNDLE)/glb --num-glb 2 --preview && mv $@.tmp $@

$(LATENTS)/.done: $(VAE_BUNDLE)/.done
	$(call say,4/7,"encode the clip-start windows of the 16- and 32-frame demo shards once with the frozen VAE -> $(LATENTS)")
	$(BIN)/python -m amm_lightning.encode_latents --bundle $(VAE_BUNDLE) --data-dir $(DEMO_DATA) \
	  --shards $(foreach f,16 32,$(foreach s,train val test,DM_4096v_$(f)f_$(s))) --text-encoder minilm --clip-start-only --out $(LATENTS)
	touch $@

$(SGTT_BUNDLE)/.done: $(LATENTS)/.done
	$(call say,5/7,"train the tiny SGTT on the cached latents ($(SGTT_STEPS) steps) and export $(SGTT_BUNDLE)")
	$(BIN)/python -m amm_lightning.train +experiment=sgtt_demo data=latents_demo trainer.max_steps=$(SGTT_STEPS) export=true export_overwrite=true \
	  data.data_dir=$(LATENTS) model.vae_bundle=$(VAE_BUNDLE) $(call bundle_args,$(SGTT_BUNDLE)) $(SGTT_ARGS)
	touch $@

$(DEMO_MESH_FALLBACK): | venv
	@mkdir -p $(@D)
	$(BIN)/python -c "import trimesh; trimesh.creation.icosphere(subdivisions=3).export('$@')"

$(SAMPLES)/.done: $(SGTT_BUNDLE)/.done $(DEMO_MESH)
	$(call say,6/7,"animate $(DEMO_MESH) with two prompts -> GLB + GIF preview + metrics")
	$(BIN)/python -m amm_lightning.sample --bundle $(SGTT_BUNDLE) --mesh $(DEMO_MESH) $(DEMO_PROMPTS) \
	  --frames 32 --steps $(SAMPLE_STEPS) --seed 0 --out $(SAMPLES)/demo.glb --preview $(SAMPLES)/demo.gif
	touch $@

# text alignment on held-out meshes with paraphrased prompts (amm_lightning/benchmark.py)
BENCH_OUT   ?= $(SGTT_BUNDLE)/benchmark
BENCH_STEPS ?= $(SAMPLE_STEPS)
# the demo's VAE knows meshes up to 4096 vertices (its subset): dragon.glb (8160) is skipped
BENCH_ARGS  ?= --max-vertices 4096
$(BENCH_OUT)/benchmark.txt: $(SGTT_BUNDLE)/.done
	$(call say,7/7,"text-alignment benchmark (held-out meshes x 9 words; paraphrased prompts) -> $(BENCH_OUT)")
	$(BIN)/python -m amm_lightning.benchmark --bundle $(SGTT_BUNDLE) --out $(BENCH_OUT) --steps $(BENCH_STEPS) \
	  --latents $(LATENTS)/DM_4096v_16f_val \
	  $(if $(wildcard $(REAL_DATA)/static/alien.glb),--static-dir $(REAL_DATA)/static,--no-static) $(BENCH_ARGS)

demo: venv demo-data $(VAE_BUNDLE)/eval_DM_4096v_16f_test.json $(SAMPLES)/.done $(BENCH_OUT)/benchmark.txt
	@printf '\n\033[1mdemo finished\033[0m\n'
	@echo "  shards:          $(DEMO_DATA)/DM_4096v_*  (manifest.json per subset)"
	@echo "  VAE bundle:      $(VAE_BUNDLE)  (eval: $(VAE_BUNDLE)/eval_DM_4096v_16f_test.json, GLBs + GIFs: $(VAE_BUNDLE)/glb)"
	@$(BIN)/python -c "import json;m=json.load(open('$(VAE_BUNDLE)/eval_DM_4096v_16f_test.json'))['metrics'];print(f\"  VAE test AVE:    {m['ave']:.4f}  (static rest-pose baseline {m['static_ave']:.4f}, ratio {m['ave']/m['static_ave']:.2f})\")"
	@echo "  latents:         $(LATENTS)"
	@echo "  SGTT bundle:     $(SGTT_BUNDLE)"
	@echo "  animations:      $(SAMPLES)/  (*.glb, *.gif previews, *_sheet.png, *_metrics.json)"
	@echo "  benchmark:       $(BENCH_OUT)/  (benchmark.txt / .json, sheets/<mesh>_<word>.png: ground truth | generated)"
	@cat $(BENCH_OUT)/benchmark.txt
	@echo "  re-run 'make demo' to redo nothing; 'make clean-demo' to start over"

clean-demo:
	rm -rf $(DEMO_DATA) $(LATENTS) runs/vae_tiny runs/sgtt_tiny $(VAE_BUNDLE) $(SGTT_BUNDLE) $(SAMPLES) $(DEMO_MESH_FALLBACK)
