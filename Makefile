# Set-up and everyday commands. `make demo` and `make test` each create the
# environment first, so either works on a fresh clone.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch's CPU wheel is pinned here, not in pyproject (an unpinned resolve
# downloads a multi-GB CUDA build), and installed from PyTorch's CPU wheel index alone
# (TORCH_INDEX; point it at a mirror, or TORCH_INDEX= to skip it): where that index cannot be
# reached, scripts/install_torch.sh falls back to the default index in one line.  Here the index's
# host does not resolve and pip's configured local wheels supply the CPU build in the same call
# (1.5-2.2 s to resolve, against 2.5-2.7 s without the index); an attempt that fails costs 0.5-0.6 s.
TORCH_PIN ?= torch==2.13.0
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
TORCH_ENV = TORCH_PIN=$(TORCH_PIN) TORCH_INDEX=$(TORCH_INDEX)
DEMO_OUT ?= out/demo

.PHONY: env blender-env demo test test-blender test-fast check-wheel check-newcomer bench eval eval-parallel data testsets train refinement ablations single-level finetune-real clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(TORCH_ENV) scripts/install_torch.sh $(BIN)/pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

env: $(BIN)/.installed

# Blender as a Python module, the real-client test's own environment (tests/test_blender_client.py):
# bpy==4.5.15 has wheels for Python 3.11 only (BLENDER_PY), is about 950 MB and brings numpy 1.26,
# so it cannot share .venv.  A failed install leaves nothing behind.
BLENDER_VENV ?= .venv-blender
BLENDER_PY ?= python3.11
BPY_PIN ?= bpy==4.5.15
$(BLENDER_VENV)/bin/.installed:
	rm -rf $(BLENDER_VENV)
	$(BLENDER_PY) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install -q $(BPY_PIN) || { rm -rf $(BLENDER_VENV); exit 1; }
	touch $@

blender-env: $(BLENDER_VENV)/bin/.installed

demo: env
	mkdir -p $(DEMO_OUT)
	$(BIN)/hmc-usd retarget sample_stages/walk_to_tall.usda --target /World/Tall \
		-o $(DEMO_OUT)/walk_to_tall.hmc.usdc --shot $(DEMO_OUT)/walk_to_tall_shot.usda --rig --overwrite
	$(BIN)/hmc-usd info $(DEMO_OUT)/walk_to_tall_shot.usda

# Everything but the Blender client test (which has its own step, test-blender).
test: env
	$(BIN)/python -m pytest -q -m "not blender"

# The Blender client test: builds .venv-blender (once; about 2 min here, most of it
# downloading bpy), then imports written shots with Blender's USD importer (about 30 s).
# Where bpy cannot be installed (no Python 3.11, no network) it says so and skips, exit 0;
# BLENDER_REQUIRED=1 (CI) makes that an error.
test-blender: env
	@if $(MAKE) --no-print-directory blender-env; then \
		$(BIN)/python -m pytest -q -m blender tests/test_blender_client.py; \
	elif [ -n "$(BLENDER_REQUIRED)" ]; then \
		echo "make test-blender: $(BPY_PIN) could not be installed with $(BLENDER_PY) (BLENDER_REQUIRED is set)" >&2; exit 1; \
	else \
		echo "make test-blender: skipped: $(BPY_PIN) could not be installed with $(BLENDER_PY) (it needs Python 3.11 and the network: BLENDER_PY=/path/to/python3.11)" >&2; \
	fi

test-fast: env
	$(BIN)/python -m pytest -q -m "not slow and not blender"

# A plain (non-editable) install, end to end (scripts/check_wheel_install.sh; 8-16 min on 2 shared cores,
# most of it installing torch and the dependencies; CHECK_REUSE_VENV=1 CHECK_DIR=... reruns in about 4):
# builds the wheel, installs it and torch into a new venv outside the repository, and from another
# folder runs hmc-usd --help, retarget on a sample stage and the README's fine-tuning command on
# $(REAL) (--steps $(CHECK_STEPS); --mix-base 0.5 when .cache/hmc_data is there).
CHECK_STEPS ?= 20
check-wheel:
	PY=$(PY) $(TORCH_ENV) REAL=$(REAL) CHECK_STEPS=$(CHECK_STEPS) scripts/check_wheel_install.sh

# A new user's walk through README.md (scripts/check_newcomer.py; about 8 min here, half of it
# installing torch and the dependencies): builds the wheel from a clean copy of the tree, runs the
# README's install block as written in a fresh venv outside the repository, then every recipe in
# order from a folder holding a copy of sample_stages/ (and two real glTF characters from $(REAL)),
# and checks that each error the walk provokes is one line naming what to fix.  CHECK_DIR=DIR keeps
# the folder; the recipes' fast part also runs in make test (tests/test_readme_recipes.py).
check-newcomer:
	PY=$(PY) $(TORCH_ENV) REAL=$(REAL) $(PY) scripts/check_newcomer.py

bench: env
	$(BIN)/python benchmarks/bench_io.py
	$(BIN)/python benchmarks/bench_coarsen.py
	$(BIN)/python benchmarks/bench_e2e.py --json benchmarks/e2e.json --plot benchmarks/e2e.png

# Training data: Anny characters + CMU pose bank into .cache/hmc_data (needs the train extra).
data: env
	$(BIN)/pip install -q -e '.[train]'
	$(BIN)/hmc-usd data build

# The fixed human / stylized test sets as USD stages (for `make eval`).
testsets: data
	$(BIN)/hmc-usd data export-testset -o .cache/testsets

# Trains the default model in five stages (about 60 + 30 + 20 + 25 + 16 min on 2 CPU cores): stage 1
# with the decoders' own translations, stage 2 fine-tunes its best checkpoint with FK translations and
# hip-height root travel, stage 3 adds the joint regressor and sharpened source rotations, stage 4
# fits the joint heads alone to the pair term on rest meshes, stage 5 does the same with half the
# characters re-tessellated (configs/README.md).  Each stage assumes the one before ran all its
# steps (check runs/*/val.csv); once a stage's last.pt exists, --resume continues it and --init is
# ignored.  Ship with scripts/ship_model.py runs/hmc_tess_fit --checkpoint last.pt --base runs/hmc_default
# --base runs/hmc_fk --base runs/hmc_joints --base runs/hmc_joint_fit (the shipped weights were
# shipped a stage at a time: stage 4's last.pt, then stage 5 with --from-shipped).
train: data
	$(BIN)/hmc-usd train --config configs/hmc_default.json -o runs/hmc_default --resume
	$(BIN)/hmc-usd train --config configs/hmc_fk.json -o runs/hmc_fk --init runs/hmc_default/best.pt --resume
	$(BIN)/hmc-usd train --config configs/hmc_joints.json -o runs/hmc_joints --init runs/hmc_fk/best.pt --resume
	$(BIN)/hmc-usd train --config configs/hmc_joint_fit.json -o runs/hmc_joint_fit --init runs/hmc_joints/best.pt --resume
	$(BIN)/hmc-usd train --config configs/hmc_tess_fit.json -o runs/hmc_tess_fit --init runs/hmc_joint_fit/last.pt --resume

# The joint refinements of the shipped weights (hmc_usd/model/joint_refinement.py; about 3 min each on
# 2 CPU cores): ridge maps from a character's shape to its joint errors, fitted on the training
# characters encoded by the shipped default heads (and builds head). Run after shipping new weights.
refinement: data
	PYTHONPATH=. $(BIN)/python scripts/fit_joint_refinement.py --heads default
	PYTHONPATH=. $(BIN)/python scripts/fit_joint_refinement.py --heads builds

# The paper's ablations under stages 2-3 of the shipped recipe (measured 2026-12-13, two at a time on 2 cores:
# w/o ref and w/o var about 50 min each, w/o HR 18, w/o HR at K = 2 24): each starts from
# runs/hmc_default/best.pt (make train's stage 1) with its switch off and is compared with
# runs/hmc_fk / runs/hmc_joints (BENCHMARKS.md ## Training).  w/o HR also gets stage 4 (10 min),
# compared with runs/hmc_joint_fit.
ABLATIONS = wo_hr wo_ref wo_var wo_hr_k2
ablations: data
	@test -f runs/hmc_default/best.pt || { echo "make ablations: runs/hmc_default/best.pt is missing (run make train's stage 1 first)" >&2; exit 2; }
	for a in $(ABLATIONS); do \
		$(BIN)/hmc-usd train --config configs/ablation_$${a}_fk.json -o runs/ablation_$${a}_fk \
			--init runs/hmc_default/best.pt --resume && \
		$(BIN)/hmc-usd train --config configs/ablation_$${a}_joints.json -o runs/ablation_$${a}_joints \
			--init runs/ablation_$${a}_fk/best.pt --resume || exit 1; \
	done
	$(BIN)/hmc-usd train --config configs/ablation_wo_hr_joint_fit.json -o runs/ablation_wo_hr_joint_fit \
		--init runs/ablation_wo_hr_joints/best.pt --resume

# The single-level model (K = 0, the SfPT setting) through the same four stages (stage 1 about as long
# as make train's, then about 20 + 13 + 14 min), the reference for the hierarchy's gain (BENCHMARKS.md ## Training).
single-level: data
	$(BIN)/hmc-usd train --config configs/single_level.json -o runs/single_level --resume
	$(BIN)/hmc-usd train --config configs/single_level_fk.json -o runs/single_level_fk --init runs/single_level/best.pt --resume
	$(BIN)/hmc-usd train --config configs/single_level_joints.json -o runs/single_level_joints --init runs/single_level_fk/best.pt --resume
	$(BIN)/hmc-usd train --config configs/single_level_joint_fit.json -o runs/single_level_joint_fit --init runs/single_level_joints/best.pt --resume

# Fine-tuning the shipped weights on the real characters (BENCHMARKS.md "Fine-tuning on your own
# characters"): on all three, and on all but CesiumMan (a character the run never saw), each on the
# library alone and mixed half and half with the base data, and on all three with CesiumMan and
# RiggedFigure paired through a joint map (same hierarchy, other names); each run keeps the last
# 20 % of every animation out of training and is scored on it.  About 4 + 6 + 4 + 6 + 6 min.
REAL ?= ../shared/data/real
FT = $(BIN)/hmc-usd train --config configs/fine_tune_user.json --init hmc_usd/model/weights/hmc_default.pt -q
FT_NOTES = --note "- \`*_mix\` against the same run without it: fine-tuning on the library alone makes the model worse on characters it did not see (human ret.); drawing half the samples from the base data (\`--mix-base 0.5\`) keeps them close to the shipped model (1.77–1.82 against 1.71; 1.83–1.96 without it)." --note "- \`ft_real_loo_*\` never saw CesiumMan: its CesiumMan rows (rec., cyc., the ret. source) show what fine-tuning does to an unseen character of the same kind." --note "- The real characters are also the real test set. These runs are scored only on frames they never trained on, and none of their weights is shipped." --note "- Held-out frames are the end of each clip. CesiumMan walks in a cycle, so its held-out poses resemble trained ones." --note "- \`ft_real_pairs_mix\` also pairs CesiumMan with RiggedFigure (\`scripts/joint_map_by_order.py\`: same hierarchy, other joint names). Its paired samples use the world-rotation transfer that defines the real set's ret. ground truth, so its real ret. rows show that definition fitted on frames it never saw."
finetune-real: data
	@test -d $(REAL) || { echo "make finetune-real: $(REAL) is missing (the real characters)" >&2; exit 2; }
	@test -f .cache/testsets/human/cases.json || { echo "make finetune-real: .cache/testsets/human is missing (run make testsets)" >&2; exit 2; }
	mkdir -p runs/lib_no_cesium
	ln -sf $(abspath $(REAL))/RiggedFigure.usda $(abspath $(REAL))/RiggedSimple.usda runs/lib_no_cesium/
	$(FT) --data $(REAL) -o runs/ft_real_all
	$(FT) --data $(REAL) -o runs/ft_real_all_mix --mix-base 0.5
	$(FT) --data runs/lib_no_cesium -o runs/ft_real_loo_all
	$(FT) --data runs/lib_no_cesium -o runs/ft_real_loo_all_mix --mix-base 0.5
	$(BIN)/python scripts/joint_map_by_order.py $(REAL)/CesiumMan.usda $(REAL)/RiggedFigure.usda -o runs/cesium_to_figure.json
	$(FT) --data $(REAL) -o runs/ft_real_pairs_mix --mix-base 0.5 --joint-map runs/cesium_to_figure.json
	$(BIN)/python benchmarks/fine_tune_real.py runs/ft_real_all runs/ft_real_all_mix runs/ft_real_loo_all \
		runs/ft_real_loo_all_mix runs/ft_real_pairs_mix --human --data-root $(dir $(abspath $(REAL))) --update-benchmarks --make $(FT_NOTES)

# Reproduces the Quality section of BENCHMARKS.md (PMD tables, JSON, figure).  Besides the shipped
# model it scores the single-level model (configs/single_level*.json) at stages 4 and 3, w/o HR at
# stages 4 and 3, the other ablations (make ablations, stage 3), runs/hmc_joints (stage 3),
# runs/hmc_fk (stage 2) and runs/hmc_default (stage 1); absent checkpoints are skipped with a note.
EVAL_METHODS ?= hmc,hmc:detail=false,hmc:densify=false,hmc:joint_source=coarsest,hmc:checkpoint=runs/single_level_joint_fit/last.pt,hmc:checkpoint=runs/single_level_joint_fit/last.pt:detail=false,hmc:checkpoint=runs/ablation_wo_hr_joint_fit/last.pt,hmc:checkpoint=runs/hmc_joints/best.pt,hmc:checkpoint=runs/single_level_joints/best.pt,hmc:checkpoint=runs/ablation_wo_hr_joints/best.pt,hmc:checkpoint=runs/ablation_wo_hr_k2_joints/best.pt,hmc:checkpoint=runs/ablation_wo_ref_joints/best.pt,hmc:checkpoint=runs/ablation_wo_var_joints/best.pt,hmc:checkpoint=runs/hmc_fk/best.pt,hmc:checkpoint=runs/hmc_default/best.pt,nn-transfer,rest-pose
EVAL_LEGEND = --legend "Methods: \`hmc\` is the shipped model (stage 4: the stage-3 network with its joint heads fitted to the pair term, \`configs/hmc_joint_fit.json\`) with detail transfer (the default: the source motion its part rig misses, carried to the target; every \`hmc\` row has it unless it says \`detail=false\`); \`hmc:detail=false\` the part rig's LBS alone; with detail, rec. on human / stylized (target mesh = source mesh) is exact by construction, so read rec. there from the \`detail=false\` rows; \`hmc:densify=false\` the same without subdividing low-poly targets; \`hmc:joint_source=coarsest\` the same weights with every level's FK through the coarse level's joint points; \`runs/single_level_joint_fit\` the single-level model trained the same way (all four stages), with and without detail; \`runs/ablation_wo_hr_joint_fit\` w/o HR through stage 4 (stage-4 runs at step 2000, \`last.pt\`, as shipped); \`runs/hmc_joints\` the stage-3 weights that stage 4 starts from (joint regressor, rotation_sharpness 2) and \`runs/single_level_joints\` its single-level counterpart; \`runs/ablation_wo_*_joints\` the paper's ablations through stages 2-3 from the same stage-1 weights (\`make ablations\`; \`wo_hr_k2\` is w/o HR one level deeper), to compare with \`runs/hmc_joints\`; \`runs/hmc_fk\` stage 2; \`runs/hmc_default\` the stage-1 weights with their stage-1 settings (decoder translations, copied root travel)."
eval: env
	$(BIN)/hmc-usd eval --methods "$(EVAL_METHODS)" --sets real,human,stylized,real-height \
		--cases .cache/testsets/human --cases .cache/testsets/stylized \
		-o benchmarks/quality.json --figure benchmarks/quality.png --update-benchmarks $(EVAL_LEGEND)

# The same tables in about half the time on 2 cores: two method groups in parallel, then
# scripts/merge_eval.py (the records do not depend on which methods ran together).
EVAL_METHODS_A ?= hmc,hmc:detail=false,hmc:densify=false,hmc:joint_source=coarsest,hmc:checkpoint=runs/single_level_joint_fit/last.pt,hmc:checkpoint=runs/single_level_joint_fit/last.pt:detail=false,hmc:checkpoint=runs/ablation_wo_hr_joint_fit/last.pt,nn-transfer,rest-pose
EVAL_METHODS_B ?= hmc:checkpoint=runs/hmc_joints/best.pt,hmc:checkpoint=runs/single_level_joints/best.pt,hmc:checkpoint=runs/ablation_wo_hr_joints/best.pt,hmc:checkpoint=runs/ablation_wo_hr_k2_joints/best.pt,hmc:checkpoint=runs/ablation_wo_ref_joints/best.pt,hmc:checkpoint=runs/ablation_wo_var_joints/best.pt,hmc:checkpoint=runs/hmc_fk/best.pt,hmc:checkpoint=runs/hmc_default/best.pt
EVAL_ARGS = --sets real,human,stylized,real-height --cases .cache/testsets/human --cases .cache/testsets/stylized
eval-parallel: env
	mkdir -p runs
	$(BIN)/hmc-usd eval --methods "$(EVAL_METHODS_A)" $(EVAL_ARGS) -o runs/eval_A.json --figure benchmarks/quality.png -q & \
	$(BIN)/hmc-usd eval --methods "$(EVAL_METHODS_B)" $(EVAL_ARGS) -o runs/eval_B.json -q; wait
	$(BIN)/python scripts/merge_eval.py runs/eval_A.json runs/eval_B.json --methods "$(EVAL_METHODS)" \
		--json benchmarks/quality.json --figure benchmarks/quality.png --update-benchmarks BENCHMARKS.md $(EVAL_LEGEND)

clean:
	rm -rf $(VENV) out .pytest_cache

# Regenerates sample_stages/ from Anny bodies and a CMU clip (needs the train extra).
sample-stages: env
	$(BIN)/pip install -q -e '.[train]'
	$(BIN)/python scripts/make_sample_stages.py
