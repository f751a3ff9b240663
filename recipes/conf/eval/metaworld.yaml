# Evaluation after training on Meta-World (recipes.common.stages.evaluate_model); episodes: 0 skips it.
seeds: [100, 101]             # held out: MT1 layouts the demos never saw
episodes: 10                  # per seed
max_steps: 150
baseline_episodes: 10         # per seed, for the expert and the random policy
num_envs: 1
overlay_anchor: 10
track_episodes: 1             # held-out expert episodes (first eval.seeds) scored for track_metrics
track_every: 4                # score the tracks of every 4th anchor of those episodes
video: true
