defaults:
  - config
  - _self_
run_dir: runs/ablate_smoke
variants: [joint, action_only]
model:
  depth: 1
data:
  num_demos: 2
  video_tasks: [reach-v3]
  videos_per_task: 1
  steps: 30
pretrain:
  steps: 2
  batch_size: 2
  warmup_steps: 1
finetune:
  steps: 2
  batch_size: 2
  warmup_steps: 1
eval:
  seeds: [100]
  episodes: 1
  max_steps: 16
  baseline_episodes: 1
