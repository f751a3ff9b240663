"""Evaluation results: per-task success counts with 95% Wilson intervals, and the report that
formats them (:class:`EvalReport`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Iterable, Mapping, Sequence

import torch

from jopat_rl.evaluation.tables import TABLE1_COLUMNS, suite_table

__all__ = ["wilson_interval", "TaskResult", "EvalReport"]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    >>> lo, hi = wilson_interval(9, 10); round(lo, 3), round(hi, 3)
    (0.596, 0.982)
    >>> wilson_interval(0, 0)
    (0.0, 1.0)
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    z = _z_value(confidence)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _z_value(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(0.5 + confidence / 2, device="cpu")).item())  # a host-side number


@dataclass
class TaskResult:
    """Outcome of ``episodes`` episodes on one task."""

    task: str
    episodes: int
    successes: int
    mean_length: float
    lengths: list[int] = field(default_factory=list)
    success_flags: list[bool] = field(default_factory=list)
    seconds: float = 0.0
    faults: list[str] = field(default_factory=list)  # one "episode i: reason" per faulted episode

    @classmethod
    def from_episodes(cls, task: str, success_flags, lengths, seconds: float = 0.0, faults=()) -> "TaskResult":
        """The result of per-episode ``success_flags`` and ``lengths`` (same order), with the counts derived."""
        flags, lens = [bool(f) for f in success_flags], [int(n) for n in lengths]
        if len(flags) != len(lens):
            raise ValueError(f"{task}: {len(flags)} success flags but {len(lens)} episode lengths")
        return cls(task=task, episodes=len(flags), successes=sum(flags),
                   mean_length=sum(lens) / len(lens) if lens else float("nan"), lengths=lens,
                   success_flags=flags, seconds=float(seconds), faults=list(faults))

    @property
    def num_faults(self) -> int:
        return len(self.faults)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    def as_dict(self) -> dict:
        out = asdict(self)
        out.update(success_rate=self.success_rate, ci95=list(self.ci95))
        return out


@dataclass
class EvalReport:
    """Per-task :class:`TaskResult` objects plus formatting helpers."""

    results: dict[str, TaskResult]

    def __getitem__(self, task: str) -> TaskResult:
        return self.results[task]

    def __iter__(self):
        return iter(self.results.values())

    def table(self) -> str:
        """Markdown table: task, SR, 95% Wilson CI, successes/episodes, mean length
        (and a ``Faults`` column when any episode ended in a simulator fault)."""
        faults = any(r.faults for r in self.results.values())
        lines = ["| Task | SR (%) | 95% CI (%) | Successes | Mean length |" + (" Faults |" if faults else ""),
                 "|---|---:|---:|---:|---:|" + ("---:|" if faults else "")]
        for r in self.results.values():
            lo, hi = r.ci95
            lines.append(
                f"| {r.task} | {100 * r.success_rate:.1f} | [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"| {r.successes}/{r.episodes} | {r.mean_length:.1f} |" + (f" {r.num_faults} |" if faults else "")
            )
        return "\n".join(lines)

    def suite_rates(self, suites: Mapping[str, Iterable[str]]) -> dict[str, float]:
        """Success rate per suite (episodes pooled over the suite's tasks)."""
        rates = {}
        for suite, tasks in suites.items():
            tasks = list(tasks)
            missing = [t for t in tasks if t not in self.results]
            if missing:
                raise KeyError(f"suite {suite!r}: tasks {missing} were not evaluated; have {list(self.results)}")
            s = sum(self.results[t].successes for t in tasks)
            n = sum(self.results[t].episodes for t in tasks)
            rates[suite] = s / n if n else float("nan")
        return rates

    def suite_table(self, suites: Mapping[str, Iterable[str]], method: str = "policy",
                    columns: Sequence[str] = TABLE1_COLUMNS) -> str:
        """One row of the paper's Table 1 (see :func:`suite_table`)."""
        return suite_table({method: self.suite_rates(suites)}, columns=columns)

    def as_dict(self) -> dict:
        return {k: v.as_dict() for k, v in self.results.items()}
