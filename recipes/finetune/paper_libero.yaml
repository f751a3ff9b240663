# Paper-scale per-suite finetuning (GPU work): 10k steps, global batch 72, cosine LR 1e-4 after
# 1000 warmup steps, AdamW wd 1e-6, from the LIBERO-90 pretrained checkpoint.
#   torchrun --nproc_per_node=8 -m recipes.finetune.main --config-name=paper_libero \
#       init_from=runs/pretrain_libero90/model_ema.pt data.root=/data/libero_10_lerobot
# From a checkpoint of another robot (DROID): add init_from_reinit=[action] (re-initialises only the action
# layers; docs/recipes.md). A checkpoint without task conditioning gets a fresh task embedding.
# Weights: as in recipes/pretrain/paper_libero90.yaml (python -m jopat_rl.pretrained_weights, or the two paths).
# then: python -m recipes.evaluate.main --config-name=libero checkpoint=runs/finetune_libero/model_ema.pt
defaults:
  - config
  - _self_
run_dir: runs/finetune_libero
device: auto                  # each torchrun process on its GPU (cuda:LOCAL_RANK); cpu only for a check
work_dir: /data/jopat_cache
init_from: ???
model:
  preset: paper               # the real encoders (SDXL VAE, ImageNet ResNet-18): jopat_rl/pretrained_weights.py
  latent_encoder_path: null   # null: $JOPAT_WEIGHTS/sdxl-vae
  encoder_weights: null       # null: $JOPAT_WEIGHTS/resnet18-f37072fd.pth
data:
  kind: lerobot
  repo_id: local/libero_10
  root: ???
  camera_key: null
finetune:
  steps: 10000
  batch_size: 72              # global: split over processes x grad_accumulation (8 GPUs: 9 each)
  lr: 1.0e-4
  schedule: cosine
  warmup_steps: 1000
  min_lr_ratio: 0.0
  ema_decay: 0.9999
  log_every: 100
  ckpt_every: 1000
eval:
  episodes: 0                 # LIBERO evaluation: recipes/evaluate (50 init states per task)
