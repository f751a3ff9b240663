# The multi-task Meta-World benchmark (paper Table 3 layout): one task-conditioned model per arm and
# training seed, every arm under the same data and compute budget (docs/recipes.md, docs/results.md).
#   python -m recipes.ablate.main                       # the whole benchmark (a long run)
#   python -m recipes.ablate.main seeds=[0]             # one training seed per arm
#   python -m recipes.ablate.main --smoke               # the pipeline on tiny data
# Resumable: training resumes from its checkpoints and every evaluated chunk of episodes is written
# atomically, so the same command continues a killed run. Several processes running the same command
# share the work: each (arm, seed) is claimed with a lock file.
# Shared groups (recipes/conf): common, data/metaworld, pretrain/tiny, finetune/tiny.
defaults:
  - common
  - data: metaworld
  - pretrain: tiny
  - finetune: tiny
  - _self_
run_dir: runs/ablate
work_dir: runs/cache
seed: 0                       # unused: each arm trains once per entry of `seeds`
seeds: [0, 1, 2]              # training seeds
logger: none
progress: false

# name -> JOPAT variant, and whether it is pretrained on the action-free videos before finetuning.
# Every arm but joint_pretrained trains from scratch on the demonstrations alone (the same data
# and steps for all, action_only included); joint_pretrained vs joint is "video-pretrained vs scratch".
arms:
  joint: {variant: joint, pretrained: false}
  latent_only: {variant: latent_only, pretrained: false}
  track_only: {variant: track_only, pretrained: false}
  no_visibility: {variant: no_visibility, pretrained: false}
  action_only: {variant: action_only, pretrained: false}
  joint_pretrained: {variant: joint, pretrained: true}
select: []                   # this process runs only these arms (empty: all); the report covers every arm
report_only: false            # true: rebuild table.md / metrics.json / benchmark.png from the files, run nothing
reference_arm: joint          # the paired differences are reference_arm minus every other arm

model:
  preset: tiny
  action_dim: null            # null: from the data's actions (Meta-World: 4)
  task_conditioning: embedding
  task_names: []              # empty: data.task + data.video_tasks, in that order

data:
  kind: metaworld
  # 6 tasks; drawer-close, window-close, plate-slide and handle-press move objects by contact, and the
  # gripper occludes the button in button-press-topdown. The scripted expert solves each in 100 steps.
  task: [reach-v3, button-press-topdown-v3, drawer-close-v3, window-close-v3, plate-slide-v3, handle-press-v3]
  num_demos: 5                # per task
  video_tasks: [button-press-v3, drawer-open-v3, window-open-v3, door-close-v3, coffee-button-v3, faucet-open-v3]
  videos_per_task: 6          # action-free, for joint_pretrained
  seed: 0                     # demo layouts: MT1(task, seed=0); evaluation uses other seeds

pretrain:
  steps: 300
  ckpt_every: 100
  keep_last: 1

finetune:
  steps: 800
  ckpt_every: 100
  keep_last: 1

eval:
  episodes: 30                # per task, training seed and arm (at most 50)
  layout_seed: 1000           # episode i of a task is layout i of MT1(task, seed=layout_seed), for every arm
  num_envs: 10                # envs stepped together (one batched policy call per replanning step)
  max_steps: 120              # the expert needs 34-81 steps on these tasks
  baselines: true             # scripted expert and random policy on the same episodes
  track_every: 4              # sampled-track metrics on every 4th anchor of one held-out expert episode per task

bootstrap:
  resamples: 10000
  seed: 0
