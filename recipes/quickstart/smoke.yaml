# The whole quickstart pipeline on tiny data (tests/test_recipes_smoke.py):
# a few steps, two evaluation episodes. The numbers it prints mean nothing.
defaults:
  - config
  - _self_

run_dir: runs/quickstart_smoke
device: auto                  # the smoke run takes the GPU too where there is one; device=cpu to force the CPU
progress: false
model:
  depth: 1
data:
  num_demos: 2
  video_tasks: [reach-v3]
  videos_per_task: 1
  steps: 30
pretrain:
  steps: 3
  batch_size: 2
  warmup_steps: 1
  ckpt_every: 0
finetune:
  steps: 3
  batch_size: 2
  warmup_steps: 1
  ckpt_every: 0
eval:
  seeds: [100]
  episodes: 1
  max_steps: 16
  baseline_episodes: 1
