# Finetuning of the tiny CPU recipes (TrainConfig fields, plus demo_fraction and use_ema); paper: cosine
# after warmup.
steps: 1600
batch_size: 16                # global: split over processes x grad_accumulation
demo_fraction: 1.0            # < 1 mixes action-free video into finetuning
use_ema: true                 # start from the pretrained EMA weights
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
precision: fp32               # fp32 | bf16 | auto (bf16 where the device has it natively; docs/performance.md)
adamw_impl: fused             # fused | foreach | for_loop (the last two give bitwise-equal steps)
compile: false                # torch.compile the DiT while training (docs/performance.md: compile time vs step time)
