"""Evaluation: success rates with 95% Wilson intervals, episode lengths and the Table-1 layout.

* :mod:`.evaluator` :func:`evaluate`, the one entry point: a list of :class:`EpisodeSpec` on N simulator
  worker processes (``num_workers=1``: serial), one batched policy call per step, resumable per-episode log,
  a crashed worker is a recorded fault; without specs, consecutive episodes per seed through a TorchRL
  collector in this process (:mod:`.collector`: in-training evaluations, the random baseline, videos);
* :mod:`.episodes` :class:`EpisodeSpec`, :func:`episode_specs`, :func:`libero_episode_specs` and the
  per-episode set-up hooks (:func:`seed_episode`, :func:`libero_init_state`);
* :mod:`.workers`, :mod:`.scheduler`, :mod:`.policy_runner`: the simulator processes, the event loop that
  serves them, and the policy side (torchrl's ``MultiStepActorWrapper`` per env slot, per-episode noise);
* :mod:`.episode_log` :class:`EpisodeLog`, the append-only per-episode JSONL behind the resume;
* :mod:`.results`  :class:`TaskResult`, :class:`EvalReport`, :func:`wilson_interval`;
* :mod:`.tables`   :func:`suite_table` (the paper's Table 1);
* :mod:`.paired`   :func:`first_episodes`, one episode per env seed, so policies pair episode by episode;
* :mod:`.statistics` hierarchical bootstrap over training seeds and episodes, paired differences of two
  arms' results (:func:`success_array`), the smallest detectable difference;
* :mod:`.track_quality` :func:`sampled_track_metrics`, the world model's sampled tracks scored
  against ground truth on held-out windows (pixel error, TAP-Vid δ_avg / OA / AJ, no-motion reference).

The fault wrapper lives with the envs (:class:`jopat_rl.envs.fault_guard.FaultGuard`) and the
video writer with the loggers (:class:`jopat_rl.loggers.MP4Logger`).
"""

from jopat_rl.evaluation.collector import episode_stats
from jopat_rl.evaluation.episode_log import EpisodeLog
from jopat_rl.evaluation.episodes import (
    EpisodeSpec,
    episode_specs,
    libero_episode_specs,
    libero_init_state,
    seed_episode,
)
from jopat_rl.evaluation.evaluator import evaluate, report_from_records
from jopat_rl.evaluation.paired import EpisodeOutcome, first_episodes
from jopat_rl.evaluation.results import EvalReport, TaskResult, wilson_interval
from jopat_rl.evaluation.statistics import (
    bootstrap_mean,
    minimum_detectable_difference,
    paired_difference,
    success_array,
)
from jopat_rl.evaluation.tables import TABLE1_COLUMNS, suite_table
from jopat_rl.evaluation.track_quality import (
    format_track_metrics,
    no_motion_tracks,
    sampled_track_metrics,
    score_tracks,
)

__all__ = ["evaluate", "episode_stats", "EpisodeSpec", "episode_specs", "libero_episode_specs", "seed_episode",
           "libero_init_state", "report_from_records",
           "EpisodeLog", "EvalReport", "TaskResult", "wilson_interval", "TABLE1_COLUMNS",
           "suite_table", "first_episodes", "EpisodeOutcome", "bootstrap_mean", "paired_difference",
           "minimum_detectable_difference", "success_array", "sampled_track_metrics", "score_tracks", "no_motion_tracks",
           "format_track_metrics"]
