# The paper's per-suite finetuning (TrainConfig.paper_finetune): 10k steps, global batch 72, cosine LR 1e-4
# after 1000 warmup steps, AdamW wd 1e-6.
defaults:
  - tiny
  - _self_
steps: 10000
batch_size: 72                # global: split over processes x grad_accumulation (8 GPUs: 9 each)
lr: 1.0e-4
schedule: cosine
warmup_steps: 1000
min_lr_ratio: 0.0
ema_decay: 0.9999
log_every: 100
ckpt_every: 1000
