"""Synthetic score streams with intermittent labels, to compare online quantile methods.

Used by `scripts/bench_iqt.py` (tables in docs/benchmarks.md) and the IQT demonstration. It
holds the two methods IQT is compared with:

- plain quantile tracking (QT) fed only the labelled steps, with no 1/p weight;
- ACI (adaptive conformal inference, Gibbs & Candes 2021): alpha_t moves by
  gamma (alpha - err_t) on each label, and the threshold is the (1 - alpha_t) empirical
  quantile of the last `window` labelled scores.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_conformal.iqt import IntermittentQuantileTracker

STREAM_KINDS = ("iid", "step_change", "slow_drift", "heavy_tailed")
LABEL_RULES = ("constant", "score_dependent")


def score_stream(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Nonnegative scores: stationary, a 4x jump halfway, a slow 4x drift, or Student-t(2)."""
    t = np.arange(n)
    if kind == "iid":
        return rng.exponential(1.0, n)
    if kind == "step_change":
        return rng.exponential(1.0, n) * np.where(t < n // 2, 1.0, 4.0)
    if kind == "slow_drift":
        return rng.exponential(1.0, n) * (1.0 + 3.0 * t / n)
    if kind == "heavy_tailed":
        return np.abs(rng.standard_t(df=2, size=n))
    raise ValueError(f"unknown stream kind {kind!r}; choose from {STREAM_KINDS}")


def label_probabilities(rule: str, scores: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """p_t per step. "score_dependent" mimics a robot that asks when unsure: p_t = 0.8 when a
    noisy signal of the score (what the robot can see) is in its top fraction, else 0.05,
    with the fraction chosen so that the mean is `p` (p >= 0.05)."""
    if rule == "constant":
        return np.full(scores.shape, p)
    if rule == "score_dependent":
        high_p, low_p = 0.8, 0.05
        fraction = float(np.clip((p - low_p) / (high_p - low_p), 0.0, 1.0))
        signal = np.log(scores + 1e-9) + rng.normal(0.0, 0.5, scores.shape)
        high = signal > np.quantile(signal, 1.0 - fraction)
        return np.where(high, high_p, low_p)
    raise ValueError(f"unknown label rule {rule!r}; choose from {LABEL_RULES}")


class AdaptiveConformal:
    """ACI with intermittent labels: updates only on labelled steps, no 1/p weight."""

    def __init__(self, alpha: float, gamma: float = 0.005, window: int = 200) -> None:
        self.alpha, self.gamma, self.window = alpha, gamma, window
        self.alpha_t = alpha
        self.scores: list[float] = []

    @property
    def q(self) -> float:
        if not self.scores:
            return 0.0
        level = float(np.clip(1.0 - self.alpha_t, 0.0, 1.0))
        return float(np.quantile(self.scores[-self.window :], level))

    def update(self, score: float) -> None:
        err = score > self.q
        self.alpha_t += self.gamma * (self.alpha - err)
        self.scores.append(score)


@dataclass
class StreamResult:
    method: str
    q: np.ndarray  # threshold in force at each step
    miss: np.ndarray  # score > threshold, at every step (labelled or not)

    @property
    def miscoverage(self) -> float:
        return float(self.miss.mean())

    @property
    def mean_width(self) -> float:
        return float(np.maximum(self.q, 0.0).mean())

    def running_coverage(self, window: int = 1000) -> np.ndarray:
        kernel = np.ones(window) / window
        return 1.0 - np.convolve(self.miss.astype(float), kernel, mode="valid")


def compare_on_stream(
    scores: np.ndarray, p: np.ndarray, rng: np.random.Generator, alpha: float = 0.1, lr: float = 0.05
) -> dict[str, StreamResult]:
    """Run IQT, QT (no 1/p) and ACI on one stream with one draw of label coin flips."""
    labelled = rng.random(scores.shape) < p
    iqt = IntermittentQuantileTracker(alpha, lr)
    qt = IntermittentQuantileTracker(alpha, lr)
    aci = AdaptiveConformal(alpha)
    traces = {name: np.empty(scores.shape) for name in ("IQT", "QT", "ACI")}
    for t, s in enumerate(scores):
        traces["IQT"][t], traces["QT"][t], traces["ACI"][t] = float(iqt.q), float(qt.q), aci.q
        if labelled[t]:
            iqt.update(s, float(p[t]))
            qt.update(s, 1.0)
            aci.update(float(s))
        else:
            iqt.update(s, float(p[t]), observed=False)
    return {name: StreamResult(name, q, scores > q) for name, q in traces.items()}


def plot_tracking(
    results: dict[str, StreamResult], scores: np.ndarray, alpha: float, title: str, path
) -> None:
    """q_t and trailing coverage of each method over time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_q, ax_c) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t = np.arange(len(scores))
    ax_q.plot(t, scores, ".", ms=1, color="0.8", label="score")
    for name, res in results.items():
        ax_q.plot(t, res.q, lw=1.2, label=f"{name} q_t")
    ax_q.set_ylim(0, np.quantile(scores, 0.995))
    ax_q.set_ylabel("threshold")
    ax_q.legend(loc="upper left", fontsize=8)
    ax_q.set_title(title)
    for name, res in results.items():
        cov = res.running_coverage()
        ax_c.plot(t[len(t) - len(cov) :], cov, lw=1.2, label=f"{name} ({1 - res.miscoverage:.3f} overall)")
    ax_c.axhline(1 - alpha, color="k", ls="--", lw=1, label=f"target {1 - alpha:.2f}")
    ax_c.set_ylabel("coverage, trailing 1000 steps")
    ax_c.set_xlabel("step")
    ax_c.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
