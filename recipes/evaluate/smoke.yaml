defaults:
  - config
  - _self_
run_dir: runs/evaluate_smoke
env:
  max_steps: 16
eval:
  seeds: [100]
  episodes: 1
  baseline_episodes: 1
