# Finetune on demonstrations with all branches, optionally mixed with action-free video,
# starting from a pretrained checkpoint (init_from; null trains from scratch).
#   python -m recipes.finetune.main init_from=runs/pretrain/model_ema.pt
#   python -m recipes.finetune.main --config-name=paper_libero init_from=... data.root=...   # GPU work
run_dir: runs/finetune
device: auto                  # auto (CUDA when available, else CPU) | cpu | cuda | cuda:N; torchrun: cuda:LOCAL_RANK
work_dir: runs/cache
seed: 0
logger: csv
num_threads: 1
progress: true
init_from: null               # runs/pretrain/model_ema (or model_ema.pt) or a checkpoints/ckpt_*.pt
init_from_reinit: []          # [action]: re-initialise action_in/action_head/action_norm (another robot's actions,
                              # e.g. DROID -> LIBERO); everything else loads strictly. A checkpoint without task
                              # conditioning always gets a fresh task embedding (docs/recipes.md)

model:
  preset: tiny
  variant: joint
  action_dim: null            # null: from the data's actions (Meta-World: 4); a value is checked against the data
  # task_conditioning (not set): embedding for data with several tasks, none for one; or +model.task_conditioning=...

# data.kind: metaworld (the keys below) | synthetic (num_samples, seed) | video_folder (+data.folder, +data.fps)
# | lerobot: a local LeRobot v3 dataset, never downloaded (docs/data.md, "LeRobot datasets"):
#   data.kind=lerobot +data.repo_id=local/two_cam +data.root=/path/to/two_cam
#   '+data.camera_key=[observation.images.front,observation.images.wrist]' (one key or a list; the first is tracked)
#   +data.state_key=observation.state +model.num_views=2 +model.state_dim=6
#   optional: +data.action_key=action +data.tasks=[...] +data.demos_per_task=50 (paper: 10/25/50 per task);
#   task conditioning: +model.task_conditioning=embedding '+model.task_names=[...]' (the dataset's task strings).
# Any other data.* key is refused. Keys this file lacks need Hydra's '+'.
data:
  kind: metaworld
  task: button-press-topdown-v3
  num_demos: 40
  video_tasks: []             # e.g. [reach-v3] with finetune.demo_fraction < 1 to mix in video
  videos_per_task: 0
  steps: 100
  camera: corner
  noise: 0.0
  seed: 0
  num_samples: 64

finetune:
  steps: 1600
  batch_size: 16              # global: split over processes x grad_accumulation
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
  ckpt_every: 400
  keep_last: 2
  precision: fp32             # fp32 | bf16 | auto (bf16 where native: ~1.3x on an AMX CPU, docs/performance.md)
  adamw_impl: fused           # fused | foreach | for_loop (the last two: bitwise the loop of a8a419c)
  compile: false              # torch.compile the DiT while training: faster steps after ~4 s (warm cache) to ~70 s of compiling

eval:                         # evaluation after training; episodes: 0 skips it
  seeds: [100, 101]
  episodes: 10
  max_steps: 150
  baseline_episodes: 10
  num_envs: 1
  overlay_anchor: 10
  track_episodes: 1           # held-out expert episodes (first eval.seeds) scored for track_metrics
  track_every: 4              # score the tracks of every 4th anchor of those episodes
  video: true

ddp:
  backend: auto

hydra:
  run:
    dir: ${run_dir}
  output_subdir: .hydra
  job:
    chdir: false
