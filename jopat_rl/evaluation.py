"""Evaluation harness: success rate with 95% Wilson intervals, episode length, Table-1 layout.

:func:`evaluate` runs a policy on one or more tasks through a TorchRL
:class:`~torchrl.collectors.Collector` that yields complete trajectories
(``trajs_per_batch``), optionally over ``num_envs`` parallel envs, for every seed in
``seeds``, and returns an :class:`EvalReport`.

Example (state-only Meta-World with the scripted expert, about 2 s):
    >>> import os; os.environ.setdefault("MUJOCO_GL", "egl")
    'egl'
    >>> from functools import partial
    >>> from jopat_rl.envs.metaworld import make_metaworld_env
    >>> from jopat_rl.experts import make_metaworld_expert
    >>> report = evaluate({"reach-v3": make_metaworld_expert("reach-v3")},
    ...                   partial(make_metaworld_env, pixels=False), episodes=3, seeds=[0])
    >>> report["reach-v3"].successes
    3
    >>> print(report.table())  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Categorical
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import RandomPolicy

from jopat_rl.keys import PIXELS, SUCCESS

__all__ = [
    "wilson_interval",
    "TaskResult",
    "EvalReport",
    "evaluate",
    "suite_table",
    "episode_stats",
    "TABLE1_COLUMNS",
    "MP4Logger",
    "FaultGuard",
    "FAULT_CODE",
    "FAULT_REASONS",
]

log = logging.getLogger(__name__)

FAULT_CODE = "fault_code"  # int64 [1] in every step of a FaultGuard env: 0 = ok, else FAULT_REASONS
FAULT_REASONS = {1: "exception in step", 2: "non-finite values", 3: "MuJoCo warning (unstable simulation)"}

TABLE1_COLUMNS = ("Spatial", "Object", "Goal", "Long")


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
    return float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(0.5 + confidence / 2)).item())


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


def suite_table(rows: Mapping[str, Mapping[str, float]], columns: Sequence[str] = TABLE1_COLUMNS) -> str:
    """Markdown table in the layout of the paper's Table 1: one row per method,
    one SR column per suite, then the unweighted ``Average`` of those columns.

    Missing suites are shown as ``-`` and left out of the average.

    >>> print(suite_table({"JOPAT": {"Spatial": 0.9, "Object": 0.8, "Goal": 0.7, "Long": 0.6}}))
    | Method | Spatial SR | Object SR | Goal SR | Long SR | Average SR |
    |---|---:|---:|---:|---:|---:|
    | JOPAT | 90.0 | 80.0 | 70.0 | 60.0 | 75.0 |
    """
    header = "| Method | " + " | ".join(f"{c} SR" for c in columns) + " | Average SR |"
    sep = "|---|" + "---:|" * (len(columns) + 1)
    lines = [header, sep]
    for method, rates in rows.items():
        cells, present = [], []
        for c in columns:
            if c in rates and rates[c] == rates[c]:
                cells.append(f"{100 * rates[c]:.1f}")
                present.append(rates[c])
            else:
                cells.append("-")
        avg = f"{100 * sum(present) / len(present):.1f}" if present else "-"
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines)


def episode_stats(batch: TensorDictBase, success_key=("next", SUCCESS)) -> tuple[list[bool], list[int]]:
    """Success flag and length of every trajectory in a flat (``traj_format="cat"``) batch."""
    ids = batch.get(("collector", "traj_ids")).reshape(-1)
    success = batch.get(success_key).reshape(ids.shape[0], -1).any(-1)
    flags, lengths = [], []
    for traj in torch.unique_consecutive(ids):
        mask = ids == traj
        flags.append(bool(success[mask].any()))
        lengths.append(int(mask.sum()))
    return flags, lengths


def _build_env(env_factory: Callable[..., EnvBase], task, seed: int, num_envs: int, parallel: bool,
               fault_tolerant: bool = False) -> tuple[EnvBase, list]:
    guards: list[FaultGuard] = []

    def make(i: int):
        kwargs = {"seed": seed + i}
        if task is not None:
            kwargs["task"] = task

        def build():
            env = env_factory(**kwargs)
            if fault_tolerant:
                env = FaultGuard(env)
                guards.append(env)  # only reachable in this process (num_envs == 1 or SerialEnv)
            return env

        return build

    if num_envs == 1:
        return make(0)(), guards
    cls = ParallelEnv if parallel else SerialEnv
    return cls(num_envs, [make(i) for i in range(num_envs)]), guards


class FaultGuard(EnvBase):
    """Ends an episode as a failure, instead of crashing the run, when the simulator faults.

    Wraps one unbatched env. A step that raises, returns NaN/inf in any float entry (state,
    qpos, reward, ...), or makes MuJoCo count a new warning (``mjData.warning``: bad
    qpos/qvel/qacc, i.e. the simulation went unstable and MuJoCo silently reset it) is replaced
    by the last good observation with ``terminated = done = True``, ``success = False``,
    ``reward = 0`` and ``fault_code`` set (:data:`FAULT_REASONS`). The reason, episode and step go
    to :attr:`faults` and the log; the next ``reset`` starts a fresh episode, so an evaluation
    continues. MuJoCo warnings are read from the first ``mj_data`` found on the env or its
    ``base_env``. Exceptions in ``reset`` are not absorbed (there is no observation to return).
    """

    def __init__(self, env: EnvBase, check_warnings: bool = True):
        if env.batch_size != torch.Size([]):
            raise ValueError(f"FaultGuard wraps one unbatched env, got batch_size={tuple(env.batch_size)}")
        super().__init__(device=env.device, batch_size=env.batch_size)
        self.env = env
        self.full_observation_spec = env.full_observation_spec.clone()
        self.full_action_spec = env.full_action_spec.clone()
        self.full_reward_spec = env.full_reward_spec.clone()
        self.full_done_spec = env.full_done_spec.clone()
        self.full_state_spec = env.full_state_spec.clone()
        self.observation_spec[FAULT_CODE] = Categorical(len(FAULT_REASONS) + 1, shape=(1,), dtype=torch.int64,
                                                        device=env.device)
        self.check_warnings = check_warnings
        self.faults: list[dict] = []
        self._last: TensorDictBase | None = None
        self._episode = -1
        self._t = 0

    def _mj_data(self):
        e = self.env
        for _ in range(8):
            d = getattr(e, "mj_data", None)
            if d is not None:
                return d
            e = getattr(e, "base_env", None)
            if e is None:
                return None
        return None

    def _warning_counts(self):
        d = self._mj_data() if self.check_warnings else None
        return None if d is None else [int(w.number) for w in d.warning]

    def _with_code(self, td: TensorDictBase, code: int) -> TensorDictBase:
        td.set(FAULT_CODE, torch.full((1,), code, dtype=torch.int64, device=self.device))
        return td

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env.reset(**kwargs)
        self._episode += 1
        self._t = 0
        self._last = out.exclude(*[k for k in out.keys() if k in self.full_done_spec.keys()]).clone()
        return self._with_code(out, 0)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._t += 1
        before = self._warning_counts()
        code, reason, out = 0, "", None
        try:
            out = self.env.step(tensordict.copy()).get("next")
        except Exception as err:  # noqa: BLE001 - any simulator error ends the episode, not the run
            code, reason = 1, f"{type(err).__name__}: {err}"
        if out is not None:
            bad = [str(k) for k, v in out.items(True, True)
                   if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()]
            after = self._warning_counts()
            if bad:
                code, reason = 2, f"non-finite values in {bad}"
            elif before is not None and after is not None and any(a > b for a, b in zip(after, before)):
                import mujoco

                names = [mujoco.mjtWarning(i).name for i, (a, b) in enumerate(zip(after, before)) if a > b]
                code, reason = 3, f"MuJoCo warning {names}"
        if code == 0:
            self._last = out.exclude(*[k for k in out.keys() if k in self.full_done_spec.keys()
                                       or k in self.full_reward_spec.keys()]).clone()
            return self._with_code(out, 0)
        self.faults.append({"episode": self._episode, "step": self._t, "code": code, "reason": reason})
        log.warning("simulator fault in episode %d at step %d (%s); the episode ends as a failure",
                    self._episode, self._t, reason)
        fail = self._last.clone()
        fail.update(self.full_reward_spec.zero())
        for key in self.full_done_spec.keys(True, True):
            flag = key[-1] if isinstance(key, tuple) else key
            fail.set(key, torch.full(self.full_done_spec[key].shape, flag in ("done", "terminated"),
                                     dtype=torch.bool, device=self.device))
        if SUCCESS in fail.keys():
            fail.set(SUCCESS, torch.zeros_like(fail.get(SUCCESS)))
        return self._with_code(fail, code)

    def _set_seed(self, seed: int | None) -> None:
        self.env.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if not self.env.is_closed:
            self.env.close()
        super().close(raise_if_closed=raise_if_closed)


def evaluate(
    policy,
    env_factory: Callable[..., EnvBase],
    episodes: int = 50,
    seeds: Sequence[int] = (0,),
    tasks: Sequence[str] | None = None,
    *,
    num_envs: int = 1,
    parallel: bool = True,
    video_dir: str | Path | None = None,
    video_key=PIXELS,
    success_key=("next", SUCCESS),
    frames_per_batch: int = 200,
    progress: bool = False,
    fault_tolerant: bool = True,
) -> EvalReport:
    """Evaluate ``policy`` for ``episodes`` episodes per seed on every task.

    Args:
        policy: a TensorDict policy (e.g. a ``TensorDictModule``), a mapping
            ``task -> policy`` (scripted experts are per task), or ``"random"`` for
            torchrl's ``RandomPolicy`` over each env's (batched) action spec.
        env_factory: called as ``env_factory(task=task, seed=seed)`` (``task`` is omitted
            when ``tasks`` is None and ``policy`` is not a mapping); must return an
            ``EnvBase`` whose steps carry ``("next", "success")``.
        episodes: complete episodes per (task, seed).
        seeds: one env (or ``num_envs`` envs seeded ``seed, seed+1, ...``) per seed.
        tasks: task names; defaults to the keys of ``policy`` if it is a mapping.
        num_envs: > 1 batches that many envs (``ParallelEnv`` if ``parallel`` else ``SerialEnv``).
        video_dir: if set, a torchrl ``VideoRecorder`` writes one mp4 per task and seed
            (the ``video_key`` frames of the whole run) under ``video_dir``.
        frames_per_batch: collector polling granularity.
        progress: print one line per finished (task, seed).
        fault_tolerant: wrap every env in :class:`FaultGuard`: a step that raises or goes
            numerically unstable ends that episode as a failure, recorded in
            ``TaskResult.faults``, and the evaluation continues.

    Returns:
        :class:`EvalReport`; ``report.table()`` gives the per-task table with 95% Wilson
        intervals, ``report.suite_table(suites)`` the Table-1 row.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if isinstance(policy, Mapping):
        policies = dict(policy)
        tasks = list(tasks) if tasks is not None else list(policies)
        missing = [t for t in tasks if t not in policies]
        if missing:
            raise KeyError(f"no policy for tasks {missing}; policy mapping has {list(policies)}")
    else:
        tasks = list(tasks) if tasks is not None else [None]
        policies = {t: policy for t in tasks}

    results: dict[str, TaskResult] = {}
    for task in tasks:
        flags: list[bool] = []
        lengths: list[int] = []
        faults: list[str] = []
        t0 = time.perf_counter()
        for seed in seeds:
            env, guards = _build_env(env_factory, task, int(seed), num_envs, parallel, fault_tolerant)
            recorder = None
            if video_dir is not None:
                env, recorder = _attach_recorder(env, video_dir, f"{task or 'env'}_seed{seed}", video_key)
            pol = policies[task]
            if isinstance(pol, str):
                if pol != "random":
                    raise ValueError(f"policy strings: only 'random' is known, got {pol!r}")
                pol = RandomPolicy(env.full_action_spec)
            collector = Collector(
                env,
                pol,
                frames_per_batch=frames_per_batch,
                total_frames=-1,
                trajs_per_batch=episodes,
                traj_format="cat",
            )
            try:
                batch = next(iter(collector))
            finally:
                collector.shutdown()
                if recorder is not None:
                    recorder.dump()
                if not env.is_closed:
                    env.close()
            if success_key not in batch.keys(True):
                raise KeyError(f"the env must output {success_key!r}; the batch has {list(batch.keys(True, True))}")
            f, lens = episode_stats(batch, success_key)
            if ("next", FAULT_CODE) in batch.keys(True):
                faults += _fault_reasons(batch, guards, len(flags), seed, episodes)
            flags += f[:episodes]
            lengths += lens[:episodes]
            if progress:
                print(f"[evaluate] {task} seed={seed}: {sum(f[:episodes])}/{episodes} successes"
                      + (f", {len(faults)} faults so far" if faults else ""))
        name = task if task is not None else "env"
        results[name] = TaskResult(
            task=name,
            episodes=len(flags),
            successes=int(sum(flags)),
            mean_length=float(sum(lengths) / len(lengths)),
            lengths=lengths,
            success_flags=flags,
            seconds=time.perf_counter() - t0,
            faults=faults,
        )
    return EvalReport(results)


def _fault_reasons(batch: TensorDictBase, guards: list, offset: int, seed: int, episodes: int) -> list[str]:
    """``"episode i (seed s): reason"`` for every trajectory of ``batch`` that ended in a fault."""
    ids = batch.get(("collector", "traj_ids")).reshape(-1)
    codes = batch.get(("next", FAULT_CODE)).reshape(ids.shape[0], -1).amax(-1)
    records = [r for g in guards for r in g.faults] if len(guards) == 1 else []
    out = []
    for i, traj in enumerate(torch.unique_consecutive(ids)[:episodes].tolist()):
        code = int(codes[ids == traj].max())
        if code:
            reason = records.pop(0)["reason"] if records else FAULT_REASONS.get(code, f"fault code {code}")
            out.append(f"episode {offset + i} (seed {seed}): {reason}")
    return out


class MP4Logger:
    """Minimal torchrl-``Logger``-compatible sink that writes each ``log_video`` call to an mp4.

    torchrl's ``CSVLogger`` writes mp4 through torchcodec, which needs the FFmpeg shared
    libraries on the system; PyAV bundles its own FFmpeg, so this works anywhere.
    Only ``log_video`` is used by :class:`torchrl.record.VideoRecorder`.
    """

    def __init__(self, log_dir: str | Path, fps: int = 30):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.files: list[Path] = []

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs) -> None:
        import av

        frames = video.reshape(-1, *video.shape[-3:])  # [T, C, H, W]
        frames = frames.permute(0, 2, 3, 1).contiguous().to(torch.uint8).cpu().numpy()
        if frames.shape[-1] == 1:
            frames = frames.repeat(3, axis=-1)
        h, w = frames.shape[1:3]
        path = self.log_dir / f"{name.replace('/', '_')}.mp4"
        with av.open(str(path), mode="w") as container:
            stream = container.add_stream("libx264", rate=self.fps)
            stream.width, stream.height = w - w % 2, h - h % 2
            stream.pix_fmt = "yuv420p"
            for frame in frames:
                vf = av.VideoFrame.from_ndarray(frame[: stream.height, : stream.width], format="rgb24")
                for packet in stream.encode(vf):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
        self.files.append(path)

    def log_scalar(self, *args, **kwargs) -> None:  # pragma: no cover - VideoRecorder does not call it
        pass


def _attach_recorder(env: EnvBase, video_dir, tag: str, video_key):
    from torchrl.record import VideoRecorder

    recorder = VideoRecorder(logger=MP4Logger(video_dir), tag=tag, in_keys=[video_key], skip=1,
                             make_grid=False)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(recorder)
    return env, recorder
