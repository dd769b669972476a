"""Trial-level evaluation metrics of the paper: success rate (SR) and stage completion rate (SCR).

The paper (Section V, "Evaluation Protocol and Metrics") decomposes every task into stages and runs
each trial as one uninterrupted rollout. Its two metrics:

- SR: the fraction of trials in which the full task is completed (every applicable stage done);
- SCR: per trial, the proportion of the applicable stages that were completed, averaged over
  trials.

A stage is *applicable* to a trial when the trial's layout calls for it; every stage of the four
tasks here applies to every trial, but outcomes from elsewhere (e.g. a real-robot log where a
layout had one block instead of two) may mark some stages as not applicable. Alongside the two
numbers this module gives the per-stage completion curve (fraction of trials with stage k
complete) and the cumulative success curve (fraction of trials with stages 1..k all complete),
as in the paper's stage-wise figure, each with a Wilson 95% score interval.

Shapes: ``n`` trials, ``k`` stages.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

# Two-sided 95% standard normal quantile.
Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / trials``.

    Returns ``(low, high)`` clipped to [0, 1]. With no trials the interval is the whole [0, 1].
    """
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(
            f"need 0 <= successes <= trials, got successes={successes}, trials={trials}"
        )
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    z2 = z * z
    denom = 1.0 + z2 / trials
    centre = (p + z2 / (2 * trials)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Metrics of a set of trials of one task."""

    stage_names: tuple[str, ...]  # stage names in order
    num_trials: int  # number of trials n
    sr: float  # success rate: fraction of trials with every applicable stage complete
    sr_ci: tuple[float, float]  # Wilson 95% interval of sr
    scr: float  # stage completion rate: mean over trials of (completed / applicable stages)
    stage_rate: tuple[float, ...]  # per stage k: fraction of trials (where applicable) with k done
    stage_ci: tuple[tuple[float, float], ...]  # Wilson 95% interval of each stage_rate
    cumulative: tuple[float, ...]  # per stage k: fraction of trials with stages 1..k all done
    cumulative_ci: tuple[tuple[float, float], ...]  # Wilson 95% interval of each cumulative

    def to_dict(self) -> dict:
        """Plain JSON-able dict (floats and lists)."""
        return {
            "stage_names": list(self.stage_names),
            "num_trials": self.num_trials,
            "sr": self.sr,
            "sr_ci": list(self.sr_ci),
            "scr": self.scr,
            "stage_rate": dict(zip(self.stage_names, self.stage_rate)),
            "stage_ci": {s: list(ci) for s, ci in zip(self.stage_names, self.stage_ci)},
            "cumulative": dict(zip(self.stage_names, self.cumulative)),
            "cumulative_ci": {s: list(ci) for s, ci in zip(self.stage_names, self.cumulative_ci)},
        }


def evaluate(
    completed: np.ndarray,
    stage_names: Sequence[str],
    applicable: np.ndarray | None = None,
) -> EvalResult:
    """SR, SCR and stage curves from per-trial stage outcomes.

    Args:
      completed: [n, k] bool, stage j of trial i was completed.
      stage_names: the k stage names in order.
      applicable: optional [n, k] bool, stage j applies to trial i (default: all apply). Every
        trial needs at least one applicable stage.
    """
    completed = np.asarray(completed)
    if completed.ndim != 2:
        raise ValueError(f"completed must be [trials, stages], got shape {completed.shape}")
    n, k = completed.shape
    if k != len(stage_names):
        raise ValueError(f"completed has {k} stages but {len(stage_names)} stage names were given")
    if n == 0:
        raise ValueError("need at least one trial to evaluate")
    completed = completed.astype(bool)
    if applicable is None:
        applicable = np.ones_like(completed)
    applicable = np.asarray(applicable).astype(bool)
    if applicable.shape != completed.shape:
        raise ValueError(
            f"applicable has shape {applicable.shape}, completed has shape {completed.shape}"
        )
    per_trial_applicable = applicable.sum(axis=1)
    if np.any(per_trial_applicable == 0):
        bad = int(np.argmax(per_trial_applicable == 0))
        raise ValueError(f"trial {bad} has no applicable stage")

    done = completed & applicable
    # A stage that does not apply to a trial cannot hold that trial back.
    done_or_na = completed | ~applicable
    success = done_or_na.all(axis=1)  # [n]
    scr_per_trial = done.sum(axis=1) / per_trial_applicable  # [n]

    stage_rate, stage_ci = [], []
    for j in range(k):
        m = int(applicable[:, j].sum())
        s = int(done[:, j].sum())
        stage_rate.append(s / m if m else float("nan"))
        stage_ci.append(wilson_interval(s, m))
    cum_ok = np.cumprod(done_or_na, axis=1).astype(bool)  # [n, k]
    cumulative = [float(cum_ok[:, j].mean()) for j in range(k)]
    cumulative_ci = [wilson_interval(int(cum_ok[:, j].sum()), n) for j in range(k)]

    n_success = int(success.sum())
    return EvalResult(
        stage_names=tuple(stage_names),
        num_trials=n,
        sr=n_success / n,
        sr_ci=wilson_interval(n_success, n),
        scr=float(scr_per_trial.mean()),
        stage_rate=tuple(float(r) for r in stage_rate),
        stage_ci=tuple(stage_ci),
        cumulative=tuple(cumulative),
        cumulative_ci=tuple(cumulative_ci),
    )


def evaluate_by_group(
    completed: np.ndarray,
    stage_names: Sequence[str],
    groups: Sequence[str],
    applicable: np.ndarray | None = None,
) -> dict[str, EvalResult]:
    """:func:`evaluate` per group label (e.g. spatial setting) plus ``"all"`` over every trial.

    ``groups`` holds one label per trial (length n).
    """
    completed = np.asarray(completed)
    groups = np.asarray(list(groups))
    if groups.shape != (completed.shape[0],):
        raise ValueError(f"{groups.shape[0]} group labels for {completed.shape[0]} trials")
    app = None if applicable is None else np.asarray(applicable)
    out = {}
    for g in dict.fromkeys(groups.tolist()):
        sel = groups == g
        out[g] = evaluate(completed[sel], stage_names, None if app is None else app[sel])
    out["all"] = evaluate(completed, stage_names, app)
    return out


PROTOCOLS = ("paper", "wide")  # evaluation protocols (see trial_plan)
PAPER_TRIALS_PER_TASK = 15  # the paper: 15 trials per task
WIDE_TRIALS_PER_CELL = 100  # ours: enough per (task, setting) cell for usable Wilson intervals


def trial_plan(settings: Sequence[str], protocol: str = "paper", trials: int | None = None):
    """How many trials each spatial setting of one task gets under an evaluation protocol.

    ``paper``: ``trials`` (default 15) per TASK, spread over its settings as evenly as possible
    (the first ``trials mod len(settings)`` settings get one more), as the paper runs them.
    ``wide``: ``trials`` (default 100, at least 100) per (task, setting) cell, for intervals.
    Returns {setting: count} in the order of ``settings``.
    """
    settings = list(settings)
    if not settings:
        raise ValueError("a task needs at least one spatial setting")
    if protocol == "paper":
        n = PAPER_TRIALS_PER_TASK if trials is None else int(trials)
        if n < 1:
            raise ValueError(f"protocol 'paper' needs at least 1 trial per task, got {n}")
        base, extra = divmod(n, len(settings))
        return {s: base + (i < extra) for i, s in enumerate(settings)}
    if protocol == "wide":
        n = WIDE_TRIALS_PER_CELL if trials is None else int(trials)
        if n < WIDE_TRIALS_PER_CELL:
            raise ValueError(
                f"protocol 'wide' runs at least {WIDE_TRIALS_PER_CELL} trials per setting, got {n}"
            )
        return {s: n for s in settings}
    raise ValueError(f"unknown protocol {protocol!r}; known: {', '.join(PROTOCOLS)}")
