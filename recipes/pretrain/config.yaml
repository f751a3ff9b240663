# Action-free video pretraining: action branch masked; latent, track and visibility losses only.
#   python -m recipes.pretrain.main                                     # Meta-World videos, CPU
#   torchrun --nproc_per_node=2 -m recipes.pretrain.main ddp.backend=gloo   # 2 CPU processes (DDP)
#   python -m recipes.pretrain.main --config-name=paper_libero90 data.root=/data/libero90   # GPU work
# Shared groups (recipes/conf): common, model/tiny, data/metaworld, pretrain/tiny.
defaults:
  - common
  - model: tiny
  - data: metaworld
  - pretrain: tiny
  - _self_
run_dir: runs/pretrain
work_dir: runs/cache
progress: true

data:
  kind: metaworld             # metaworld | synthetic | video_folder | lerobot
  task: null                  # no demonstrations in pretraining
  num_demos: 0
  num_samples: 64             # data.kind=synthetic only

ddp:
  backend: auto               # auto (nccl on GPU, gloo on CPU) | gloo | nccl; used under torchrun
