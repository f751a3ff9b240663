defaults:
  - config
  - _self_
run_dir: runs/pretrain_smoke
progress: false
model:
  depth: 1
data:
  video_tasks: [reach-v3]
  videos_per_task: 1
  steps: 30
pretrain:
  steps: 4
  batch_size: 2
  warmup_steps: 1
  ckpt_every: 2
