"""Prediction intervals around action chunks, calibrated by IQT (docs/method.md).

Action dimensions are split into score groups, each with its own trackers, because a metre
and a radian are not comparable:

- "signed": per dimension two trackers at alpha/2, q_hi for s = a* - a_hat and q_lo for
  s = a_hat - a*; interval [a_hat - q_lo, a_hat + q_hi] (asymmetric when the policy is biased).
- "norm": one tracker for s = ||a*_g - a_hat_g||_2; region a ball of radius q around a_hat_g
  (reported per dimension as its bounding box).

Every horizon step h of a chunk has its own trackers. A label for control step t verifies the
prediction made at step t - h for horizon h, so `ChunkIntervals` keeps the chunks predicted
in the last H steps and one label updates every horizon it verifies (delayed feedback).

Optional normalised scores: with a state-dependent spread sigma (same shape as the chunk),
scores are s / sigma and the interval is a_hat +- q * sigma.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lerobot_conformal._kernels import chunk_uncertainty, observe_chunk
from lerobot_conformal.iqt import IntermittentQuantileTracker, check_finite

SCORE_KINDS = ("signed", "norm")
REDUCTIONS = ("mean", "max")


@dataclass
class ScoreGroup:
    """A named group of action dimensions that share a score kind."""

    name: str
    dims: list[int]
    kind: str = "signed"

    def __post_init__(self) -> None:
        if self.kind not in SCORE_KINDS:
            raise ValueError(
                f"score group {self.name!r}: kind must be one of {SCORE_KINDS}, got {self.kind!r}"
            )
        if not self.dims:
            raise ValueError(f"score group {self.name!r} has no dims")
        self.dims = [int(d) for d in self.dims]


def default_groups(action_dim: int) -> list[ScoreGroup]:
    """Every action dimension its own signed pair."""
    return [ScoreGroup(f"dim{d}", [d], "signed") for d in range(action_dim)]


def validate_groups(groups: Sequence[ScoreGroup], action_dim: int) -> None:
    names = [g.name for g in groups]
    if len(set(names)) != len(names):
        raise ValueError(f"score group names must be unique, got {names}")
    seen: dict[int, str] = {}
    for group in groups:
        for d in group.dims:
            if not 0 <= d < action_dim:
                raise ValueError(f"score group {group.name!r}: dim {d} is outside 0..{action_dim - 1}")
            if d in seen:
                raise ValueError(f"action dim {d} is in both {seen[d]!r} and {group.name!r}")
            seen[d] = group.name
    missing = sorted(set(range(action_dim)) - set(seen))
    if missing:
        raise ValueError(f"action dims {missing} are in no score group; every dim needs one")


@dataclass
class UncertaintySpec:
    """How u_t is read off the interval: which groups, which horizon steps, mean or max."""

    groups: list[str] | None = None  # None: the group named "position" if there is one, else every group
    horizon_steps: int = 5  # the first this many horizon steps of the chunk
    reduce: str = "mean"

    def __post_init__(self) -> None:
        if self.reduce not in REDUCTIONS:
            raise ValueError(f"uncertainty reduce must be one of {REDUCTIONS}, got {self.reduce!r}")
        if self.horizon_steps < 1:
            raise ValueError(f"uncertainty horizon_steps must be >= 1, got {self.horizon_steps}")


@dataclass
class ChunkInterval:
    """The interval of one predicted chunk: per horizon step and action dim."""

    prediction: np.ndarray  # (H, D)
    lo: np.ndarray  # (H, D)
    hi: np.ndarray  # (H, D)
    radius: np.ndarray  # (H, n_norm_groups): ball radii of the norm groups
    width: np.ndarray  # (H, n_groups): mean width per group (ball: its diameter)
    group_names: list[str] = field(default_factory=list)
    # With normalised scores: sigma (H, D) and the norm trackers' q (H, n_norm_groups), since
    # a norm group's region is then the ellipsoid ||(a - a_hat) / sigma|| <= q, not a ball.
    sigma: np.ndarray | None = None
    radius_unit: np.ndarray | None = None


class ChunkIntervals:
    """IQT trackers for every (horizon step, score group) of an action chunk.

    Args:
        action_dim: D.
        horizon: H, the number of tracked horizon steps (the chunk length).
        groups: the score groups; default every dim its own signed pair.
        alpha, lr, window, schedule, p_min, decay_eps: IQT settings (see iqt.py). Signed
            trackers run at alpha/2 each side, norm trackers at alpha.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        groups: Sequence[ScoreGroup] | None = None,
        *,
        alpha: float = 0.1,
        lr: float = 0.05,
        window: int | None = 100,
        schedule: str = "constant",
        p_min: float = 1e-3,
        decay_eps: float = 0.01,
    ) -> None:
        if action_dim < 1 or horizon < 1:
            raise ValueError(f"action_dim and horizon must be >= 1, got {action_dim}, {horizon}")
        self.action_dim = int(action_dim)
        self.horizon = int(horizon)
        self.groups = list(groups) if groups is not None else default_groups(self.action_dim)
        validate_groups(self.groups, self.action_dim)
        self.alpha = float(alpha)
        self.signed_dims = np.array(
            [d for g in self.groups if g.kind == "signed" for d in g.dims], dtype=np.int64
        )
        self.norm_groups = [g for g in self.groups if g.kind == "norm"]
        # Membership matrix (D, n_norm): squared residuals @ membership = squared group norms.
        self._membership = np.zeros((self.action_dim, len(self.norm_groups)))
        self._norm_dim_group = np.full(self.action_dim, -1, dtype=np.int64)
        for j, g in enumerate(self.norm_groups):
            self._membership[g.dims, j] = 1.0
            self._norm_dim_group[g.dims] = j
        self._norm_dims = np.flatnonzero(self._norm_dim_group >= 0)
        iqt_kwargs = dict(lr=lr, window=window, schedule=schedule, p_min=p_min, decay_eps=decay_eps)
        # signed[..., 0] tracks s = a* - a_hat (q_hi), signed[..., 1] s = a_hat - a* (q_lo).
        self.signed = IntermittentQuantileTracker(
            alpha / 2, shape=(self.horizon, len(self.signed_dims), 2), **iqt_kwargs
        )
        self.norm = IntermittentQuantileTracker(
            alpha, shape=(self.horizon, len(self.norm_groups)), **iqt_kwargs
        )
        self._width_signed, self._width_norm = self._width_matrices()
        # For the compiled u_t: each signed dim's and norm tracker's group, dims per group
        # (a norm group counts as one: its width is the diameter, not a mean over dims).
        group_of_dim = {d: j for j, g in enumerate(self.groups) for d in g.dims}
        self._signed_group = np.array([group_of_dim[int(d)] for d in self.signed_dims], dtype=np.int64)
        self._norm_group = np.array([self.groups.index(g) for g in self.norm_groups], dtype=np.int64)
        self._group_size = np.array(
            [len(g.dims) if g.kind == "signed" else 1 for g in self.groups], dtype=np.float64
        )
        self._selected_cache: dict = {}
        self._no_label = np.zeros(self.action_dim)
        self._p_buffer = np.ones(1)
        self._verified = np.zeros((self.horizon, 2), dtype=np.int64)  # (slot, horizon) pairs
        # Score buffers the chunk kernel reuses (flat, the trackers' layout).
        self._signed_scores = np.zeros(self.signed.size)
        self._norm_scores = np.zeros(self.norm.size)
        self._signed_issued = np.zeros(self.signed.size)
        self._norm_issued = np.zeros(self.norm.size)
        self.clear_history()

    def _width_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Matrices turning per-dim widths (H, D) and ball radii (H, n_norm) into per-group
        widths (H, n_groups) with one product each: a signed group's mean width over its
        dims, a norm group's diameter."""
        signed = np.zeros((self.action_dim, len(self.groups)))
        norm = np.zeros((len(self.norm_groups), len(self.groups)))
        for j, g in enumerate(self.groups):
            if g.kind == "signed":
                signed[g.dims, j] = 1.0 / len(g.dims)
            else:
                norm[self.norm_groups.index(g), j] = 2.0
        return signed, norm

    @property
    def group_names(self) -> list[str]:
        return [g.name for g in self.groups]

    # ------------------------------------------------------------- warm start
    def set_q0(
        self, signed: np.ndarray | float | None = None, norm: np.ndarray | float | None = None
    ) -> None:
        """Set the warm start: signed of shape (H, n_signed, 2) [hi, lo], norm (H, n_norm)."""
        if signed is not None:
            self.signed.set_q0(signed)
        if norm is not None:
            self.norm.set_q0(norm)

    def calibrate(
        self, predictions: np.ndarray, targets: np.ndarray, valid: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Split-conformal warm start from held-out (prediction, target) chunk pairs.

        predictions, targets: (N, H, D); valid: (N, H) bool (False where the target runs past
        the episode end). Sets q0 to the (1 - alpha/2) quantile of each signed score and the
        (1 - alpha) quantile of each norm score, per horizon step, with the finite-sample
        correction ceil((n + 1)(1 - a)) / n. Returns the q0 arrays.
        """
        residual, valid = self._calibration_residuals(predictions, targets, valid)
        q_signed, q_norm = self._conformal_quantiles(residual, valid)
        self.set_q0(signed=q_signed, norm=q_norm)
        return {"signed": q_signed, "norm": q_norm}

    def recalibrate(self, predictions: np.ndarray, targets: np.ndarray, valid: np.ndarray | None = None,
                    min_count: int = 20) -> bool:  # fmt: skip
        """Re-warm-start the current quantiles from fresh held-out (prediction, target) pairs,
        e.g. of a policy just fine-tuned: every tracker's q becomes the split-conformal
        quantile of its fresh scores (as calibrate() computes them) and its step scale's
        window restarts from the largest of them; counters and q0 are kept. All or nothing:
        when some horizon step has fewer than `min_count` valid pairs nothing changes (a
        mix of fresh and stale trackers would make u_t, which averages horizons, mean
        neither). Returns whether the trackers moved."""
        residual, valid = self._calibration_residuals(predictions, targets, valid)
        if valid.sum(axis=0).min() < max(int(min_count), 1):
            return False
        (q_signed, q_norm), (max_signed, max_norm) = self._conformal_quantiles(residual, valid, with_max=True)
        self.signed.set_q(q_signed, window_scale=max_signed)
        self.norm.set_q(q_norm, window_scale=max_norm)
        return True

    def _calibration_residuals(self, predictions, targets, valid) -> tuple[np.ndarray, np.ndarray]:
        """Checked (targets - predictions, valid) of calibration pairs (N, H, D)."""
        predictions = np.asarray(predictions, dtype=np.float64)
        targets = np.asarray(targets, dtype=np.float64)
        expected = (predictions.shape[0], self.horizon, self.action_dim)
        if predictions.shape != expected or targets.shape != expected:
            raise ValueError(
                f"calibration arrays have shapes {predictions.shape} and {targets.shape}, expected {expected}"
            )
        valid = np.ones(expected[:2], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        check_finite("calibration predictions", predictions)
        check_finite("calibration targets", targets)
        return targets - predictions, valid

    def _conformal_quantiles(self, residual: np.ndarray, valid: np.ndarray, with_max: bool = False):
        """Split-conformal quantiles per tracker from residuals (N, H, D) (0 where no row);
        with_max: also each tracker's largest |score|, as ((q_signed, q_norm), (max_signed, max_norm))."""
        signed_scores = np.stack([residual[..., self.signed_dims], -residual[..., self.signed_dims]], axis=-1)
        norm_scores = np.sqrt((residual**2) @ self._membership)
        q_signed, q_norm = np.zeros(self.signed.shape), np.zeros(self.norm.shape)
        max_signed, max_norm = np.zeros(self.signed.shape), np.zeros(self.norm.shape)
        for h in range(self.horizon):
            rows = valid[:, h]
            if rows.sum() == 0:
                continue
            q_signed[h] = conformal_quantile(signed_scores[rows, h], 1 - self.alpha / 2)
            q_norm[h] = conformal_quantile(norm_scores[rows, h], 1 - self.alpha)
            max_signed[h] = np.abs(signed_scores[rows, h]).max(axis=0)
            max_norm[h] = norm_scores[rows, h].max(axis=0)
        if with_max:
            return (q_signed, q_norm), (max_signed, max_norm)
        return q_signed, q_norm

    # ---------------------------------------------------------------- intervals
    def _check_chunk(self, name: str, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != self.action_dim or not 1 <= chunk.shape[0] <= self.horizon:
            raise ValueError(
                f"{name} has shape {chunk.shape}, expected (h, {self.action_dim}) with 1 <= h <= {self.horizon}"
            )
        check_finite(name, chunk)
        return chunk

    def _check_sigma(self, sigma: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
        if sigma is None:
            return None
        sigma = np.asarray(sigma, dtype=np.float64)
        if sigma.shape != shape:
            raise ValueError(f"sigma has shape {sigma.shape}, expected {shape} (the chunk's)")
        check_finite("sigma", sigma)
        if np.any(sigma <= 0):
            raise ValueError("sigma must be positive everywhere")
        return sigma

    def interval(self, chunk: np.ndarray, sigma: np.ndarray | None = None, offset: int = 0) -> ChunkInterval:
        """Interval of a chunk whose first row is horizon step `offset`."""
        chunk = self._check_chunk("chunk", chunk)
        n = chunk.shape[0]
        if offset < 0 or offset + n > self.horizon:
            raise ValueError(
                f"rows {offset}..{offset + n - 1} exceed the {self.horizon} tracked horizon steps"
            )
        sigma = self._check_sigma(sigma, chunk.shape)
        scale = np.ones_like(chunk) if sigma is None else sigma
        q_signed = self.signed._q.reshape(self.signed.shape)[offset : offset + n]
        q_norm = self.norm._q.reshape(self.norm.shape)[offset : offset + n]
        up = np.zeros_like(chunk)
        down = np.zeros_like(chunk)
        # Quantiles can go negative early on (q tracks down below 0 when every score is
        # smaller); an interval never extends past the prediction the wrong way.
        up[:, self.signed_dims] = q_signed[..., 0]
        down[:, self.signed_dims] = q_signed[..., 1]
        radius_unit = np.maximum(q_norm, 0.0)
        if self._norm_dims.size:
            ball = radius_unit[:, self._norm_dim_group[self._norm_dims]]
            up[:, self._norm_dims] = ball
            down[:, self._norm_dims] = ball
        up = np.maximum(up, 0.0) * scale  # sigma > 0: clamping before or after scaling is the same
        down = np.maximum(down, 0.0) * scale
        lo = chunk - down
        hi = chunk + up
        if self.norm_groups:
            # A ball in sigma-scaled coordinates: report its radius with the group's mean sigma.
            group_scale = (scale @ self._membership) / self._membership.sum(axis=0)
            radius = radius_unit * group_scale
        else:
            radius = np.zeros((n, 0))
        width = (hi - lo) @ self._width_signed + radius @ self._width_norm
        if sigma is None:
            return ChunkInterval(chunk, lo, hi, radius, width, self.group_names)
        return ChunkInterval(
            chunk, lo, hi, radius, width, self.group_names, sigma=sigma, radius_unit=radius_unit
        )

    def contains(self, interval: ChunkInterval, row: int, label: np.ndarray) -> bool:
        """Whether `label` lies in the interval's region at row `row` (box and balls)."""
        return bool(self.group_contains(interval, row, label).all())

    def group_contains(self, interval: ChunkInterval, row: int, label: np.ndarray) -> np.ndarray:
        """Per score group (in `group_names` order): whether `label` lies in that group's
        region at row `row` (a signed group: its box; a norm group: its ball)."""
        label = np.asarray(label, dtype=np.float64)
        inside_dim = (label >= interval.lo[row]) & (label <= interval.hi[row])  # the box, per dim
        inside = np.empty(len(self.groups), dtype=bool)
        signed_ok = np.ones(len(self.groups), dtype=bool)
        np.logical_and.at(signed_ok, self._signed_group, inside_dim[self.signed_dims])
        inside[:] = signed_ok
        if self.norm_groups:
            residual = label - interval.prediction[row]
            if interval.sigma is None:
                distance = np.sqrt((residual**2) @ self._membership)
                inside[self._norm_group] = distance <= interval.radius[row] + 1e-12
            else:  # the trackers' own region: ||r / sigma|| <= q
                distance = np.sqrt(((residual / interval.sigma[row]) ** 2) @ self._membership)
                inside[self._norm_group] = distance <= interval.radius_unit[row] + 1e-12
        return inside

    def _uncertainty_columns(self, spec: UncertaintySpec) -> list[int]:
        if spec.groups is not None:
            names = spec.groups
        else:
            names = ["position"] if "position" in self.group_names else self.group_names
        unknown = [n for n in names if n not in self.group_names]
        if unknown:
            raise ValueError(f"uncertainty groups {unknown} unknown; score groups are {self.group_names}")
        return [self.group_names.index(n) for n in names]

    def uncertainty(self, interval: ChunkInterval, spec: UncertaintySpec) -> float:
        """u_t: the chosen groups' widths over the first horizon steps, reduced by mean or max."""
        widths = interval.width[: spec.horizon_steps, self._uncertainty_columns(spec)]
        return float(widths.mean() if spec.reduce == "mean" else widths.max())

    def uncertainty_at(self, offset: int, spec: UncertaintySpec) -> float:
        """u_t straight from the quantiles, for horizons offset.. (no sigma: without normalised
        scores the widths do not depend on the prediction). Same value as uncertainty() of
        the interval, at a fraction of the cost: the ask gate reads it every step."""
        stop = min(offset + spec.horizon_steps, self.horizon)
        if not 0 <= offset < stop:
            raise ValueError(f"horizon offset {offset} outside the {self.horizon} tracked steps")
        key = tuple(spec.groups) if spec.groups is not None else None
        selected = self._selected_cache.get(key)
        if selected is None:
            selected = np.zeros(len(self.groups), dtype=bool)
            selected[self._uncertainty_columns(spec)] = True
            self._selected_cache[key] = selected
        return float(
            chunk_uncertainty(
                self.signed._q,
                self.norm._q,
                self._signed_group,
                self._norm_group,
                self._group_size,
                selected,
                offset,
                stop,
                spec.reduce == "max",
            )  # fmt: skip
        )

    # --------------------------------------------------------- delayed feedback
    def clear_history(self) -> None:
        """Forget the recorded predictions (a new episode); the trackers keep their state."""
        self._history_pred = np.zeros((self.horizon, self.horizon, self.action_dim))
        self._history_sigma = np.ones((self.horizon, self.horizon, self.action_dim))
        self._history_step = np.full(self.horizon, np.iinfo(np.int64).min // 2, dtype=np.int64)
        self._history_rows = np.zeros(self.horizon, dtype=np.int64)  # rows each chunk predicted
        # the quantiles each chunk's interval was issued with (flat, the trackers' layout)
        self._history_q_signed = np.zeros((self.horizon, self.signed.size))
        self._history_q_norm = np.zeros((self.horizon, self.norm.size))

    def record(self, step: int, chunk: np.ndarray, sigma: np.ndarray | None = None) -> None:
        """Remember the chunk predicted at control step `step` (row h is for step + h)."""
        chunk = self._check_chunk("chunk", chunk)
        sigma = self._check_sigma(sigma, chunk.shape)
        slot = step % self.horizon
        n = chunk.shape[0]
        self._history_pred[slot] = 0.0
        self._history_pred[slot, :n] = chunk
        self._history_sigma[slot] = 1.0
        if sigma is not None:
            self._history_sigma[slot, :n] = sigma
        self._history_step[slot] = step
        self._history_rows[slot] = n
        self._history_q_signed[slot] = self.signed._q
        self._history_q_norm[slot] = self.norm._q

    def earlier_predictions(self, step: int, rows: int) -> list[list[np.ndarray]]:
        """What the chunks recorded before control step `step` (and still in the history)
        predicted for steps step .. step + rows - 1: per step, a list of (D,) action rows in
        history-slot order (views into the history; empty where no earlier chunk reached)."""
        predictions: list[list[np.ndarray]] = [[] for _ in range(rows)]
        for slot in range(self.horizon):
            start = int(self._history_step[slot])
            if start >= step or start < step - self.horizon:
                continue
            for h in range(rows):
                j = step + h - start
                if j < self._history_rows[slot]:
                    predictions[h].append(self._history_pred[slot, j])
        return predictions

    def observe(self, step: int, label: np.ndarray | None, p: float) -> dict[str, Any]:
        """A step's feedback: `label` (the expert's action at `step`, or None if unlabelled)
        and the probability p that it would be labelled. Updates, for every recorded chunk
        that predicted this step, the trackers of the horizon it predicted it at.

        Returns {"horizons": the h's verified, "signed_err": (H, S, 2), "norm_err": (H, G)},
        the errors False outside those horizons. All checks happen before any change.
        """
        p_value = float(p)
        if not 0.0 < p_value <= 1.0:
            raise ValueError(f"p must be in (0, 1], got {p}")
        has_label = label is not None
        if has_label:
            label = np.asarray(label, dtype=np.float64)
            if label.shape != (self.action_dim,):
                raise ValueError(f"label has shape {label.shape}, expected ({self.action_dim},)")
            if not math.isfinite(label.sum()):  # one reduction; names the entries if it fails
                check_finite("label", label)
        else:
            label = self._no_label
        signed, norm = self.signed, self.norm
        signed_err = np.zeros(signed.size, dtype=bool)
        norm_err = np.zeros(norm.size, dtype=bool)
        self._p_buffer[0] = max(p_value, signed.p_min)
        m = observe_chunk(
            signed._fstate, signed._istate, signed._window_buffer, signed._params,
            norm._fstate, norm._istate, norm._window_buffer, norm._params,
            self._history_pred, self._history_sigma, self._history_step, self._history_rows,
            self._history_q_signed, self._history_q_norm, int(step),
            label, has_label, self.signed_dims, self._norm_dim_group, self._p_buffer,
            self._signed_scores, signed_err, self._norm_scores, norm_err, self._verified,
            self._signed_issued, self._norm_issued,
        )  # fmt: skip
        if m < 0:
            raise ValueError(
                f"label at step {step} cannot be scored: {self._non_finite_scores(step, p_value)}; no tracker was updated"
            )
        return {
            "horizons": self._verified[:m, 1].copy(),
            "signed_err": signed_err.reshape(signed.shape),
            "norm_err": norm_err.reshape(norm.shape),
        }

    def _non_finite_scores(self, step: int, p: float) -> str:
        """Which (horizon, group) scores of a refused label were not finite (the kernel left
        them in its score buffers), or, if all were, that its update would overflow q."""
        signed = self._signed_scores.reshape(self.signed.shape)
        norm = self._norm_scores.reshape(self.norm.shape)
        names, signed_names = [], [self.groups[int(j)].name for j in self._signed_group]
        for slot in range(self.horizon):
            h = step - int(self._history_step[slot])
            if not 0 <= h < int(self._history_rows[slot]):
                continue
            for j, name in enumerate(signed_names):
                if not np.all(np.isfinite(signed[h, j])):
                    names.append(f"horizon {h} {name} (dim {int(self.signed_dims[j])}) = {signed[h, j, 0]}")
            for j, g in enumerate(self.norm_groups):
                if not np.isfinite(norm[h, j]):
                    names.append(f"horizon {h} {g.name} = {norm[h, j]}")
        if not names:
            largest = max(
                np.abs(self._signed_scores).max(initial=0.0), np.abs(self._norm_scores).max(initial=0.0)
            )
            return f"residual scores up to {largest:.3g} at p = {p:g} would move q past the float range"
        return (
            "non-finite residual scores at "
            + ", ".join(names[:6])
            + (f" and {len(names) - 6} more" if len(names) > 6 else "")
        )

    # ----------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, np.ndarray]:
        state = {f"signed.{k}": v for k, v in self.signed.state_dict().items()}
        state.update({f"norm.{k}": v for k, v in self.norm.state_dict().items()})
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.signed.load_state_dict(
            {k[len("signed.") :]: v for k, v in state.items() if k.startswith("signed.")}
        )
        self.norm.load_state_dict({k[len("norm.") :]: v for k, v in state.items() if k.startswith("norm.")})

    def reset(self) -> None:
        """Back to the warm start, history cleared."""
        self.signed.reset()
        self.norm.reset()
        self.clear_history()


def conformal_quantile(scores: np.ndarray, level: float) -> np.ndarray:
    """Split-conformal quantile along axis 0: the ceil((n+1) level)-th smallest score
    (the max when that rank exceeds n)."""
    scores = np.asarray(scores, dtype=np.float64)
    n = scores.shape[0]
    rank = min(int(np.ceil((n + 1) * level)), n)
    return np.sort(scores, axis=0)[rank - 1]


__all__ = [
    "ChunkInterval",
    "ChunkIntervals",
    "ScoreGroup",
    "UncertaintySpec",
    "conformal_quantile",
    "default_groups",
]
