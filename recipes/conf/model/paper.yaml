# The paper preset with its pretrained encoders (jopat_rl/pretrained_weights.py: python -m jopat_rl.pretrained_weights).
defaults:
  - tiny
  - _self_
preset: paper                 # the real encoders; paper_architecture: same shapes, weight-free stand-ins
latent_encoder_path: null     # SDXL VAE diffusers folder; null: $JOPAT_WEIGHTS/sdxl-vae
encoder_weights: null         # ResNet-18 ImageNet state_dict; null: $JOPAT_WEIGHTS/resnet18-f37072fd.pth
