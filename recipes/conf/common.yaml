# The settings every recipe shares; each recipe's config.yaml lists this file first in its defaults.
defaults:
  - hydra_outputs
  - _self_
device: auto                  # auto (CUDA when available, else CPU) | cpu | cuda | cuda:N; torchrun: cuda:LOCAL_RANK
seed: 0
logger: csv                   # csv | tensorboard | wandb (offline) | none
num_threads: 1                # torch threads; 1 is fastest on a shared 2-core CPU (2 threads oversubscribe)
