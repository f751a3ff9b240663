"""Success rates over training seeds and episodes: hierarchical bootstrap, paired differences, power.

A benchmark cell holds ``success[seed, task, episode]`` (bool) for one arm: every training seed is
evaluated on the same tasks and the same episode seeds (:func:`~jopat_rl.evaluation.paired.first_episodes`,
or :func:`~jopat_rl.evaluation.evaluate` on the same specs), so two arms' arrays pair element by element.

* :func:`success_array` stacks the reports of one arm (one :class:`~jopat_rl.evaluation.results.EvalReport`
  per training seed) into that array, so a paired comparison is a function of two arms' evaluator results:
  ``paired_difference(success_array(reports_a), success_array(reports_b))``.

* :func:`bootstrap_mean` resamples training seeds, then episodes within each (seed, task), and
  returns the mean success with its percentile interval: both sources of variance are in it.
* :func:`paired_difference` applies the *same* resampled indices to two arms, so the interval of
  ``mean(a) - mean(b)`` keeps the pairing of episodes (same layouts) and of seed slots.
* :func:`minimum_detectable_difference` is the difference a two-sided test at ``alpha`` detects with
  probability ``power``, from the bootstrap standard error of the difference:
  ``(z_{1 - alpha/2} + z_{power}) * se``.

Example:
    >>> import torch
    >>> a = torch.ones(3, 2, 30, dtype=torch.bool)
    >>> b = torch.zeros(3, 2, 30, dtype=torch.bool); b[:, :, :15] = True
    >>> m, lo, hi = bootstrap_mean(a, resamples=200)
    >>> (m, lo, hi)
    (1.0, 1.0, 1.0)
    >>> d = paired_difference(a, b, resamples=2000)
    >>> round(d["difference"], 2), d["low"] > 0.3, d["high"] < 0.7
    (0.5, True, True)
"""

from __future__ import annotations

import math

import torch

__all__ = ["bootstrap_mean", "paired_difference", "minimum_detectable_difference", "bootstrap_indices",
           "success_array"]


def success_array(reports, tasks=None) -> torch.Tensor:
    """``success [seeds, tasks, episodes]`` (bool) of one arm: ``reports`` holds one
    :class:`~jopat_rl.evaluation.results.EvalReport` per training seed, each over the same episodes of
    ``tasks`` (default: the first report's tasks), in their order.

    Example:
        >>> from jopat_rl.evaluation.results import EvalReport, TaskResult
        >>> r = EvalReport({"reach-v3": TaskResult.from_episodes("reach-v3", [True, False], [40, 150])})
        >>> success_array([r, r]).shape
        torch.Size([2, 1, 2])
    """
    reports = list(reports)
    if not reports:
        raise ValueError("success_array: no reports")
    tasks = list(tasks) if tasks is not None else [r.task for r in reports[0]]
    rows = []
    for i, report in enumerate(reports):
        missing = [t for t in tasks if t not in report.results]
        if missing:
            raise KeyError(f"report {i}: no result for tasks {missing}; it has {list(report.results)}")
        rows.append([report[t].success_flags for t in tasks])
    counts = {(i, t): len(f) for i, row in enumerate(rows) for t, f in zip(tasks, row)}
    if len(set(counts.values())) != 1:
        raise ValueError(f"success_array: every (report, task) needs the same number of episodes, got {counts}")
    return torch.tensor(rows, dtype=torch.bool)


def _check(success: torch.Tensor, name: str = "success") -> torch.Tensor:
    if success.ndim != 3 or min(success.shape) < 1:
        raise ValueError(f"{name}: expected a [seeds, tasks, episodes] array with no empty axis, "
                         f"got shape {list(success.shape)}")
    return success.float()


def _host_generator(seed: int, x: torch.Tensor) -> torch.Generator:
    """The resampling generator on the success flags' device: the CPU for every caller (the flags
    are host-side episode results), so the numbers do not depend on whether a GPU is present."""
    return torch.Generator(device=x.device).manual_seed(seed)


def bootstrap_indices(shape: tuple[int, int, int], resamples: int, generator: torch.Generator):
    """Seed indices ``[R, S]`` and, per resampled seed and task, episode indices ``[R, S, T, E]``."""
    s, t, e = shape
    seeds = torch.randint(0, s, (resamples, s), generator=generator, device=generator.device)
    episodes = torch.randint(0, e, (resamples, s, t, e), generator=generator, device=generator.device)
    return seeds, episodes


def _resampled_means(x: torch.Tensor, seeds: torch.Tensor, episodes: torch.Tensor) -> torch.Tensor:
    """Mean of ``x [S, T, E]`` under each of the ``R`` resamplings: ``[R]``."""
    picked = x[seeds]  # [R, S, T, E]: the resampled seeds
    return torch.gather(picked, 3, episodes).mean(dim=(1, 2, 3))


def _interval(values: torch.Tensor, confidence: float) -> tuple[float, float]:
    q = torch.tensor([(1 - confidence) / 2, (1 + confidence) / 2], dtype=values.dtype, device=values.device)
    lo, hi = torch.quantile(values, q).tolist()
    return lo, hi


def bootstrap_mean(success: torch.Tensor, resamples: int = 10_000, confidence: float = 0.95,
                   seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)`` of ``success [seeds, tasks, episodes]`` (module doc)."""
    x = _check(success)
    g = _host_generator(seed, x)
    means = _resampled_means(x, *bootstrap_indices(tuple(x.shape), resamples, g))
    return (float(x.mean()), *_interval(means, confidence))


def paired_difference(a: torch.Tensor, b: torch.Tensor, resamples: int = 10_000, confidence: float = 0.95,
                      seed: int = 0, power: float = 0.8) -> dict:
    """``mean(a) - mean(b)`` with its paired bootstrap interval, standard error and detectable difference.

    ``a`` and ``b`` are ``[seeds, tasks, episodes]`` over the same tasks and episode seeds.
    """
    xa, xb = _check(a, "a"), _check(b, "b")
    if xa.shape != xb.shape:
        raise ValueError(f"paired arms need the same [seeds, tasks, episodes], got {list(xa.shape)} and "
                         f"{list(xb.shape)}")
    g = _host_generator(seed, xa)
    idx = bootstrap_indices(tuple(xa.shape), resamples, g)
    diffs = _resampled_means(xa, *idx) - _resampled_means(xb, *idx)
    lo, hi = _interval(diffs, confidence)
    se = float(diffs.std())
    return {"difference": float(xa.mean() - xb.mean()), "low": lo, "high": hi, "se": se,
            "detectable": minimum_detectable_difference(se, 1 - confidence, power)}


def _z(p: float) -> float:
    return float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(p, dtype=torch.float64, device="cpu")))  # a host-side number


def minimum_detectable_difference(se: float, alpha: float = 0.05, power: float = 0.8) -> float:
    """Smallest true difference a two-sided level-``alpha`` test detects with probability ``power``.

    >>> round(minimum_detectable_difference(0.05), 3)
    0.14
    """
    if not (0 < alpha < 1 and 0 < power < 1) or se < 0 or math.isnan(se):
        raise ValueError(f"need 0 < alpha, power < 1 and se >= 0, got alpha={alpha}, power={power}, se={se}")
    return (_z(1 - alpha / 2) + _z(power)) * se
