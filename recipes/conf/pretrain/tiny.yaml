# Action-free pretraining of the tiny CPU recipes (jopat_rl.training.TrainConfig fields); paper: constant LR
# after warmup.
steps: 400
batch_size: 16                # global: split over processes x grad_accumulation
lr: 1.0e-3
weight_decay: 1.0e-6
betas: [0.9, 0.999]
schedule: constant
warmup_steps: 50
min_lr_ratio: 0.0
grad_clip: 1.0
ema_decay: 0.999
log_every: 10
ckpt_every: 200
keep_last: 2
precision: fp32               # fp32 | bf16 | auto (bf16 where the device has it natively; docs/performance.md)
adamw_impl: fused             # fused | foreach | for_loop (the last two give bitwise-equal steps)
compile: false                # torch.compile the DiT while training (docs/performance.md: compile time vs step time)
