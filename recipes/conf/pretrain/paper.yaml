# The paper's pretraining (appendix, tab:hyperparams; TrainConfig.paper_pretrain): 100k steps, global batch
# 144, constant LR 1e-4 after 1000 warmup steps, AdamW (wd 1e-6, betas 0.9/0.999).
defaults:
  - tiny
  - _self_
steps: 100000
batch_size: 144               # global: split over processes x grad_accumulation
lr: 1.0e-4
schedule: constant
warmup_steps: 1000
ema_decay: 0.9999
log_every: 100
ckpt_every: 5000
keep_last: 3
