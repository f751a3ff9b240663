# Paper-scale pretraining on a folder of action-free videos (DROID, or any video folder) for the
# SO-101 experiments (GPU work): same optimisation as paper_libero90.yaml.
#   torchrun --nproc_per_node=8 -m recipes.pretrain.main --config-name=paper_droid_so101 \
#       data.folder=/data/droid_mp4     # weights: as in paper_libero90.yaml (python -m jopat_rl.pretrained_weights)
defaults:
  - paper_libero90
  - _self_
run_dir: runs/pretrain_droid
device: auto                  # each torchrun process on its GPU (cuda:LOCAL_RANK); cpu only for a check
model:
  action_dim: 4               # SO-101 ee_delta actions [dx, dy, dz, grasp]; a video folder has none to read
data:
  kind: video_folder
  folder: ???
  fps: 10
