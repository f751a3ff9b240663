# Meta-World without any download: scripted-expert demos of data.task and action-free videos of
# data.video_tasks (actions dropped), with simulator ground-truth point tracks cached under work_dir/tracks.
task: button-press-topdown-v3
num_demos: 40
video_tasks: [button-press-topdown-wall-v3, button-press-v3, reach-v3]
videos_per_task: 8
steps: 100                    # frames per rollout
camera: corner
noise: 0.0                    # Gaussian noise added to the expert's actions
seed: 0                       # layouts MT1(task, seed); eval.seeds must differ
