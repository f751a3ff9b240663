"""Evaluation: success rates with 95% Wilson intervals, episode lengths and the Table-1 layout.

* :mod:`.loop`     :func:`evaluate`, complete episodes through a TorchRL collector, in this process (or a
  lockstep ``ParallelEnv``/``SerialEnv``), with optional videos: small runs and the in-training evaluations;
* :mod:`.parallel` :func:`evaluate_parallel`, benchmark scale: a list of :class:`EpisodeSpec` on N simulator
  worker processes, one batched policy call per step, resumable per-episode log, a crashed worker is a
  recorded fault (the evaluation recipe's path);
* :mod:`.episode_log` :class:`EpisodeLog`, the append-only per-episode JSONL behind the resume;
* :mod:`.results`  :class:`TaskResult`, :class:`EvalReport`, :func:`wilson_interval`;
* :mod:`.tables`   :func:`suite_table` (the paper's Table 1);
* :mod:`.paired`   :func:`first_episodes`, one episode per env seed, so policies pair episode by episode;
* :mod:`.statistics` hierarchical bootstrap over training seeds and episodes, paired differences,
  the smallest detectable difference;
* :mod:`.track_quality` :func:`sampled_track_metrics`, the world model's sampled tracks scored
  against ground truth on held-out windows (pixel error, TAP-Vid δ_avg / OA / AJ, no-motion reference).

The fault wrapper lives with the envs (:class:`jopat_rl.envs.fault_guard.FaultGuard`) and the
video writer with the loggers (:class:`jopat_rl.loggers.MP4Logger`).
"""

from jopat_rl.evaluation.episode_log import EpisodeLog
from jopat_rl.evaluation.loop import episode_stats, evaluate
from jopat_rl.evaluation.paired import EpisodeOutcome, first_episodes
from jopat_rl.evaluation.parallel import EpisodeSpec, episode_specs, evaluate_parallel, libero_episode_specs
from jopat_rl.evaluation.results import EvalReport, TaskResult, wilson_interval
from jopat_rl.evaluation.statistics import bootstrap_mean, minimum_detectable_difference, paired_difference
from jopat_rl.evaluation.tables import TABLE1_COLUMNS, suite_table
from jopat_rl.evaluation.track_quality import (
    format_track_metrics,
    no_motion_tracks,
    sampled_track_metrics,
    score_tracks,
)

__all__ = ["evaluate", "episode_stats", "evaluate_parallel", "EpisodeSpec", "episode_specs", "libero_episode_specs",
           "EpisodeLog", "EvalReport", "TaskResult", "wilson_interval", "TABLE1_COLUMNS",
           "suite_table", "first_episodes", "EpisodeOutcome", "bootstrap_mean", "paired_difference",
           "minimum_detectable_difference", "sampled_track_metrics", "score_tracks", "no_motion_tracks",
           "format_track_metrics"]
