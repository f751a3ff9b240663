# Evaluate a checkpoint with jopat_rl.evaluation.evaluate and write the paper-style table.
#   python -m recipes.evaluate.main checkpoint=runs/quickstart/finetune/model_ema.pt
#   python -m recipes.evaluate.main --config-name=libero checkpoint=... eval.num_workers=15  # the LIBERO protocol
# Every finished episode is appended to run_dir/episodes.jsonl; rerunning the same command resumes.
defaults:
  - common                    # recipes/conf/common.yaml: device, seed, logger, num_threads
  - _self_
run_dir: runs/evaluate
checkpoint: ???               # model_ema/ (save_pretrained), model_ema.pt (JOPATWorldModel.save) or checkpoints/ckpt_*.pt
use_ema: true
model:
  action_dim: null            # optional: refuse a checkpoint with another action size (the env's is always checked)

env:
  kind: metaworld             # metaworld | libero | so101
  tasks: [button-press-topdown-v3]
  camera: corner              # metaworld: a camera, or one per model view (num_views=2: [corner, gripperPOV])
  max_steps: 150
  suites: {}                  # libero: {Spatial: libero_spatial, ...} -> Table 1 row

eval:
  seeds: [100, 101]
  episodes: 10                # per seed (libero: per task, walking the 50 init states)
  num_envs: 1                 # in-process envs of the video path (eval.video=true)
  num_workers: 1              # simulator worker processes (jopat_rl.evaluation.workers); one core each
  baselines: true             # metaworld: the scripted expert on the first baseline_episodes of the same episodes (paired), random on the same seeds
  baseline_episodes: 10
  video: false
