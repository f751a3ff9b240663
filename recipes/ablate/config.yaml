# Ablation under one data and compute budget (paper Table 3 / Table 6 spirit):
# every variant gets the same demos, the same action-free videos, the same pretraining and
# finetuning steps and batch sizes, and the same held-out evaluation seeds.
#   python -m recipes.ablate.main                                    # the five variants
#   python -m recipes.ablate.main variants=[joint] arms=[scratch,pretrained] data.num_demos=10   # pretrain vs scratch
run_dir: runs/ablate
work_dir: runs/cache
seed: 0
logger: csv
num_threads: 1
progress: false

variants: [joint, latent_only, track_only, no_visibility, action_only]
arms: [pretrained]            # pretrained: video pretraining then finetuning; scratch: finetuning only
# action_only has no future-state branch, so video pretraining cannot train anything in it: it
# runs as "scratch" with the same finetuning budget (noted in the table).

model:
  preset: tiny
  action_dim: null            # null: from the data's actions (Meta-World: 4); a value is checked against the data

data:
  kind: metaworld
  task: button-press-topdown-v3
  num_demos: 40
  video_tasks: [button-press-topdown-wall-v3, button-press-v3, reach-v3]
  videos_per_task: 8
  steps: 100
  camera: corner
  noise: 0.0
  seed: 0

pretrain:
  steps: 200
  batch_size: 16
  lr: 1.0e-3
  weight_decay: 1.0e-6
  betas: [0.9, 0.999]
  schedule: constant
  warmup_steps: 50
  min_lr_ratio: 0.0
  grad_clip: 1.0
  ema_decay: 0.999
  log_every: 10
  ckpt_every: 0
  keep_last: 1
  precision: fp32             # fp32 | bf16 | auto (bf16 where native: ~1.3x on an AMX CPU, docs/performance.md)
  adamw_impl: fused           # fused | foreach | for_loop (the last two: bitwise the loop of a8a419c)
  compile: false              # torch.compile the DiT while training: faster steps after ~4 s (warm cache) to ~70 s of compiling

finetune:
  steps: 600
  batch_size: 16
  demo_fraction: 1.0
  use_ema: true
  lr: 1.0e-3
  weight_decay: 1.0e-6
  betas: [0.9, 0.999]
  schedule: cosine
  warmup_steps: 50
  min_lr_ratio: 0.05
  grad_clip: 1.0
  ema_decay: 0.995
  log_every: 10
  ckpt_every: 0
  keep_last: 1
  precision: fp32             # fp32 | bf16 | auto (bf16 where native: ~1.3x on an AMX CPU, docs/performance.md)
  adamw_impl: fused           # fused | foreach | for_loop (the last two: bitwise the loop of a8a419c)
  compile: false              # torch.compile the DiT while training: faster steps after ~4 s (warm cache) to ~70 s of compiling

eval:
  seeds: [100, 101]
  episodes: 10
  max_steps: 150
  baseline_episodes: 10
  num_envs: 1
  overlay_anchor: 10
  video: false

hydra:
  run:
    dir: ${run_dir}
  output_subdir: .hydra
  job:
    chdir: false
