# JOPAT quickstart on Meta-World, no download (docs/recipes.md):
#   1. scripted-expert demos of data.task + action-free videos of data.video_tasks (actions dropped)
#   2. simulator ground-truth point tracks (cached under work_dir/tracks)
#   3. pretrain the tiny preset on the videos (action branch masked), then finetune on the demos
#   4. evaluate on held-out seeds, next to the scripted expert and a random policy
#   5. write run_dir/{metrics.json, loss_curves.png, success_table.md, tracks_heldout.png, rollout.mp4}
# Shared groups (recipes/conf): common, data/metaworld, pretrain/tiny, finetune/tiny, eval/metaworld.
defaults:
  - common
  - data: metaworld
  - pretrain: tiny
  - finetune: tiny
  - eval: metaworld
  - _self_
run_dir: runs/quickstart
work_dir: runs/cache          # track caches + replay-buffer memmaps (reused by later runs)
progress: true

model:                        # overrides of JOPATConfig.tiny() (64x64, 10x10 grid, depth 4, hidden 128)
  variant: joint
  action_dim: null            # null: from the data's actions (Meta-World: 4); a value is checked against the data
