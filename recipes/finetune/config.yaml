# Finetune on demonstrations with all branches, optionally mixed with action-free video,
# starting from a pretrained checkpoint (init_from; null trains from scratch).
#   python -m recipes.finetune.main init_from=runs/pretrain/model_ema.pt
#   python -m recipes.finetune.main --config-name=paper_libero init_from=... data.root=...   # GPU work
# Shared groups (recipes/conf): common, model/tiny, data/metaworld, finetune/tiny, eval/metaworld.
# model.task_conditioning (not set): embedding for data with several tasks, none for one; or
# +model.task_conditioning=...
defaults:
  - common
  - model: tiny
  - data: metaworld
  - finetune: tiny
  - eval: metaworld
  - _self_
run_dir: runs/finetune
work_dir: runs/cache
progress: true
init_from: null               # runs/pretrain/model_ema (or model_ema.pt) or a checkpoints/ckpt_*.pt
init_from_reinit: []          # [action]: re-initialise action_in/action_head/action_norm (another robot's actions,
                              # e.g. DROID -> LIBERO); everything else loads strictly. A checkpoint without task
                              # conditioning always gets a fresh task embedding (docs/recipes.md)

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
  video_tasks: []             # e.g. [reach-v3] with finetune.demo_fraction < 1 to mix in video
  videos_per_task: 0
  num_samples: 64

ddp:
  backend: auto
