# OOD evaluation (paper Table 7 layout: rows = tasks, columns = variants / checkpoints compared).
#   python -m recipes.ood_eval.main run_dir=runs/ood_eval
#   python -m recipes.ood_eval.main tasks=[button-press-topdown-v3] episodes=5 seeds=[100,101] \
#       +policies.jopat=runs/quickstart/finetune/model_ema.pt select=[clean,occluder]
defaults:
  - hydra_outputs             # recipes/conf/hydra_outputs.yaml: Hydra's files under run_dir/.hydra
  - _self_
run_dir: runs/ood_eval        # table.md, results.json and the resolved config.yaml
env: metaworld            # metaworld | libero
device: auto              # auto (CUDA when available, else CPU) | cpu | cuda | cuda:N (checkpoint policies)
tasks: [reach-v3, push-v3, button-press-v3]
episodes: 4               # per task, variant, policy and seed
seeds: [0]
max_steps: 150            # tiny scale; Meta-World's own horizon is 500
camera: corner
image_size: 64            # JOPATConfig.tiny() frames; a checkpoint's own cfg.image_size wins
render: true              # render pixels even for state-based policies (exercises the perturbed render path)

# columns: name -> perturbation spec (jopat_rl.envs.perturbations.parse_perturbations)
variants:
  clean: none
  widen_init: widen_init                    # object start xy + U(-5 cm, 5 cm)
  occluder: occluder                        # visual box between camera and target
  distractor: distractor                    # visual object next to the target
  camera_jitter: camera_jitter              # +-3 cm, +-3 deg
  lighting+recolour: lighting+recolour
  all: widen_init+occluder+camera_jitter+lighting+recolour
select: []                # run only these variants, in this order (empty: all of them)

# rows are tasks; one table per policy (columns = variants) and, with several policies,
# one table per variant (columns = policies). A policy is "expert" (scripted, reads the state),
# "random", or a checkpoint path loaded with jopat_rl.modules.JOPATWorldModel.load;
# add one with +policies.NAME=PATH, drop one with ~policies.NAME.
policies:
  expert: expert
  random: random

# LIBERO (env: libero): the variants are LIBERO-PRO suites / jopat-rl init-range widening,
# see jopat_rl.envs.perturbations.libero.LIBERO_OOD_VARIANTS; tasks are libero_10 task ids.
libero:
  suite: libero_10
  variants: [clean, init_range, object, distractor]
