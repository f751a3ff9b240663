# Paper-scale pretraining (GPU work, not run on the CPU machine): LIBERO-90 videos as action-free
# data, the paper's optimisation (recipes/conf/pretrain/paper.yaml) and the paper preset (224x224,
# ResNet-18, SDXL VAE latents, 25x25 tracks).
#   torchrun --nproc_per_node=8 -m recipes.pretrain.main --config-name=paper_libero90 \
#       data.root=/data/libero_90_lerobot model.latent_encoder_path=/models/sdxl-vae \
#       model.encoder_weights=/models/resnet18.pth
# batch_size is global (144 on any number of GPUs: 8 x 18, 4 x 36, 1 x 144; add grad_accumulation
# when a GPU's share does not fit). Tracks: CoTracker3 offline (python -m jopat_rl.data.track_cache) into work_dir/tracks.
defaults:
  - config
  - override model: paper
  - override pretrain: paper
  - _self_
run_dir: runs/pretrain_libero90
device: auto                  # each torchrun process on its GPU (cuda:LOCAL_RANK); cpu only for a check
work_dir: /data/jopat_cache
data:
  kind: lerobot
  repo_id: local/libero_90
  root: ???
  camera_key: null
