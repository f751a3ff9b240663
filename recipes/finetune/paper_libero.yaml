# Paper-scale per-suite finetuning (GPU work): the paper's optimisation (recipes/conf/finetune/paper.yaml)
# from the LIBERO-90 pretrained checkpoint.
#   torchrun --nproc_per_node=8 -m recipes.finetune.main --config-name=paper_libero \
#       init_from=runs/pretrain_libero90/model_ema.pt data.root=/data/libero_10_lerobot
# From a checkpoint of another robot (DROID): add init_from_reinit=[action] (re-initialises only the action
# layers; docs/recipes.md). A checkpoint without task conditioning gets a fresh task embedding.
# Weights: as in recipes/pretrain/paper_libero90.yaml (python -m jopat_rl.pretrained_weights, or the two paths).
# then: python -m recipes.evaluate.main --config-name=libero checkpoint=runs/finetune_libero/model_ema.pt
defaults:
  - config
  - override model: paper
  - override finetune: paper
  - _self_
run_dir: runs/finetune_libero
device: auto                  # each torchrun process on its GPU (cuda:LOCAL_RANK); cpu only for a check
work_dir: /data/jopat_cache
init_from: ???
data:
  kind: lerobot
  repo_id: local/libero_10
  root: ???
  camera_key: null
eval:
  episodes: 0                 # LIBERO evaluation: recipes/evaluate (50 init states per task)
