"""Intermittent Quantile Tracking (IQT): online quantiles calibrated from sparse labels.

This module is the numerical core of ConformalDAgger (docs/method.md, "IQT") and imports
nothing from lerobot. One `IntermittentQuantileTracker` holds an array of independent
trackers; each keeps a quantile q of its score stream and moves it only when a label
arrives, by a step divided by the probability p that the label would arrive:

    err_t   = 1{ s_t > q_t }                         (only where labelled)
    q_{t+1} = q_t + gamma_t / p_t * (err_t - alpha)

Dividing by p_t makes the expected update equal to the full-feedback one, so long-run
miscoverage stays at alpha over *all* steps, even when labels are rare or arrive more often
when the score is large (a robot asking for help when unsure).

The per-step update is one compiled loop (numba, in _kernels.py, which says why); input
checks stay here in Python.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_conformal._kernels import (
    _ERRORS,
    _LABELS,
    _Q,
    _SLOT,
    _STEPS,
    _WEIGHTED_ERRORS,
    _WINDOW_MAX,
    iqt_step,
)

SCHEDULES = ("constant", "decaying")
_NONE = np.zeros(0, dtype=np.bool_)  # "no mask" for the compiled step
_NO_THRESHOLD = np.zeros(0)  # "judge against the current q" for the compiled step


def _describe_bad_entries(mask: np.ndarray, values: np.ndarray, limit: int = 5) -> str:
    """Human-readable list like "(0, 3)=nan, (2, 1)=inf" of the offending entries."""
    bad = np.argwhere(mask)
    parts = []
    for index in bad[:limit]:
        key = tuple(int(i) for i in index)
        parts.append(f"{key if len(key) != 1 else key[0]}={values[tuple(index)]}")
    more = f" and {len(bad) - limit} more" if len(bad) > limit else ""
    return ", ".join(parts) + more


def check_finite(name: str, values: np.ndarray, where: np.ndarray | None = None) -> None:
    """Raise ValueError naming the NaN/inf entries of `values` (only those in `where`)."""
    bad = ~np.isfinite(values)
    if where is not None:
        bad &= where
    if bad.any():
        raise ValueError(f"{name} has non-finite entries at {_describe_bad_entries(bad, values)}")


def as_exact_shape(name: str, value: Any, shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    """Convert to an array of exactly `shape`; a scalar is broadcast, any other shape raises."""
    array = np.asarray(value, dtype=dtype)
    if array.ndim == 0:
        return np.broadcast_to(array, shape)
    if array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}, expected {shape} (the trackers' shape)")
    return array


def _as_mask(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    if (
        isinstance(value, np.ndarray)
        and value.dtype == np.bool_
        and value.shape == shape
        and value.flags.c_contiguous
    ):
        return value  # the common case, without copies
    return np.ascontiguousarray(as_exact_shape(name, value, shape, dtype=bool))


class IntermittentQuantileTracker:
    """An array of independent IQT trackers of any `shape`.

    Args:
        alpha: target miscoverage in (0, 1): long-run fraction of steps with score > q.
        lr: learning rate. With `window=k` the step is gamma = lr * B, B the largest |score|
            among the tracker's last k labelled scores (the current one included, so the
            very first label already moves q): scale-free, lr needs no retuning per robot.
            With `window=None` the step is gamma = lr.
        shape: the trackers' array shape, e.g. (horizon, action_dim).
        window: k for the scale-free step above, or None for a fixed step.
        q0: warm start, a scalar or an array of `shape` (e.g. held-out residual quantiles).
        p_min: label probabilities are clamped below by p_min so one update stays bounded.
        schedule: "constant", or "decaying": gamma is multiplied by n^(-1/2 - decay_eps),
            n the number of labels that tracker has seen (this one included).
        decay_eps: the eps of the decaying schedule.
    """

    def __init__(
        self,
        alpha: float,
        lr: float,
        shape: tuple[int, ...] | int = (),
        *,
        window: int | None = 100,
        q0: float | np.ndarray = 0.0,
        p_min: float = 1e-3,
        schedule: str = "constant",
        decay_eps: float = 0.01,
    ) -> None:
        if not 0.0 < float(alpha) < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        if not (np.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a positive finite number, got {lr}")
        if window is not None and (int(window) != window or window < 1):
            raise ValueError(f"window must be a positive integer or None, got {window}")
        if not 0.0 < float(p_min) <= 1.0:
            raise ValueError(f"p_min must be in (0, 1], got {p_min}")
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if not decay_eps >= 0:
            raise ValueError(f"decay_eps must be >= 0, got {decay_eps}")
        self.alpha = float(alpha)
        self.lr = float(lr)
        self.shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(s) for s in shape)
        self.window = None if window is None else int(window)
        self.p_min = float(p_min)
        self.schedule = schedule
        self.decay_eps = float(decay_eps)
        q0_array = np.array(as_exact_shape("q0", q0, self.shape), dtype=np.float64)
        check_finite("q0", q0_array)
        self._q0 = q0_array
        self.size = int(np.prod(self.shape, dtype=np.int64))
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to q0 with no labels seen."""
        n = self.size
        self._fstate = np.zeros((3, n), dtype=np.float64)  # q, sum of err / p, window max
        self._fstate[_Q] = self._q0.reshape(n)
        self._istate = np.zeros((4, n), dtype=np.int64)  # labels, steps, errors, window slot
        # Ring buffer of the last k |scores| per tracker (a 1-slot placeholder without a
        # window, so the compiled step has one signature).
        self._window_buffer = np.zeros((self.window or 1, n), dtype=np.float64)
        self._scalar_p = np.ones(1)
        self._params = np.array(
            [
                self.alpha,
                self.lr,
                float(self.window is not None),
                0.5 + self.decay_eps if self.schedule == "decaying" else 0.0,
            ]
        )

    # Named views of the state rows.
    _q = property(lambda self: self._fstate[_Q])
    _weighted_errors = property(lambda self: self._fstate[_WEIGHTED_ERRORS])
    _window_max = property(lambda self: self._fstate[_WINDOW_MAX])
    _labels = property(lambda self: self._istate[_LABELS])
    _steps = property(lambda self: self._istate[_STEPS])
    _errors = property(lambda self: self._istate[_ERRORS])

    @property
    def q(self) -> np.ndarray:
        """Current quantiles, of the trackers' shape (a copy)."""
        return self._q.reshape(self.shape).copy()

    @property
    def q0(self) -> np.ndarray:
        return self._q0.copy()

    def set_q0(self, q0: float | np.ndarray, reset: bool = True) -> None:
        """Replace the warm start (e.g. from calibration data); by default also reset to it."""
        q0_array = np.array(as_exact_shape("q0", q0, self.shape), dtype=np.float64)
        check_finite("q0", q0_array)
        self._q0 = q0_array
        if reset:
            self.reset()

    def set_q(
        self, q: np.ndarray, where: np.ndarray | None = None, window_scale: np.ndarray | None = None
    ) -> None:
        """Move the current quantiles to `q` (only where `where` is True), keeping counters
        and the warm start. For a re-warm-start when the scores' source changes, e.g. a
        fine-tuned policy (see ChunkIntervals.recalibrate). With `window_scale`, the step
        scale's window of those trackers restarts too, holding just that value (the largest
        fresh score): the old window's scores came from the old source as well."""
        q_array = np.array(as_exact_shape("q", q, self.shape), dtype=np.float64)
        mask = (
            np.ones(self.shape, dtype=bool)
            if where is None
            else np.asarray(as_exact_shape("where", where, self.shape, dtype=bool))
        )
        check_finite("q", q_array, where=mask)
        scale = None
        if window_scale is not None:
            scale = np.abs(
                np.array(as_exact_shape("window_scale", window_scale, self.shape), dtype=np.float64)
            ).reshape(-1)
            check_finite("window_scale", scale.reshape(self.shape), where=mask)
        flat = mask.reshape(-1)
        self._q[flat] = q_array.reshape(-1)[flat]
        if scale is not None and self.window is not None:
            self._window_buffer[:, flat] = 0.0
            self._window_buffer[0, flat] = scale[flat]
            self._istate[_SLOT, flat] = 1 % self.window
            self._window_max[flat] = scale[flat]

    # ----------------------------------------------------------------- update
    def update(
        self,
        scores: np.ndarray | float,
        p: np.ndarray | float,
        observed: np.ndarray | bool | None = None,
        *,
        active: np.ndarray | bool | None = None,
    ) -> np.ndarray:
        """One step of every tracker; returns err (bool, False where not observed).

        Args:
            scores: the step's scores, of the trackers' shape. Entries that are not observed
                are ignored and may be NaN (a placeholder for "no label").
            p: probability, fixed before the coin flip, that this step would be labelled
                (scalar or trackers' shape), in (0, 1]; clamped below by p_min.
            observed: bool mask of the trackers that got a label now (default: all).
            active: bool mask of the trackers that take part in this step at all (default:
                all). Only active steps count in the 1/p-weighted miscoverage estimate; a
                tracker with nothing to verify at this step (no prediction for that
                horizon yet) is inactive. `observed` must lie within `active`.
        """
        shape = self.shape
        if (
            isinstance(scores, np.ndarray)
            and scores.dtype == np.float64
            and scores.shape == shape
            and scores.flags.c_contiguous
        ):
            scores_arr = scores  # the common case, without conversions
        else:
            scores_arr = np.ascontiguousarray(as_exact_shape("scores", scores, shape))
        if isinstance(p, (float, int)) and not isinstance(p, bool):
            if not 0.0 < p <= 1.0:  # also rejects NaN
                raise ValueError(f"p must be in (0, 1], got {p}")
            p_flat = self._scalar_p  # reused one-element buffer: no allocation per step
            p_flat[0] = max(float(p), self.p_min)
        else:
            p_arr = np.asarray(p, dtype=np.float64)
            if p_arr.ndim and p_arr.shape != shape:
                raise ValueError(f"p has shape {p_arr.shape}, expected {shape} (the trackers' shape)")
            p_ok = (p_arr > 0.0) & (p_arr <= 1.0)
            if not np.all(p_ok):
                bad = _describe_bad_entries(~np.broadcast_to(p_ok, shape), np.broadcast_to(p_arr, shape))
                raise ValueError(f"p must be in (0, 1], got {bad}")
            p_flat = np.maximum(p_arr, self.p_min).reshape(-1)
        obs = None if observed is None else _as_mask("observed", observed, shape)
        act = None if active is None else (obs if active is observed else _as_mask("active", active, shape))
        if act is not None:
            if obs is None:
                obs = act
            elif obs is not act and np.any(obs & ~act):
                raise ValueError("observed must be a subset of active: a label for an inactive tracker")
        # From here on the state changes, in one compiled loop (which first checks that
        # every observed score is finite, and changes nothing if not).
        n = self.size
        err = np.empty(n, dtype=np.bool_)
        ok = iqt_step(
            self._fstate, self._istate, self._window_buffer, scores_arr.reshape(n),
            _NONE if obs is None else obs.reshape(n), _NONE if act is None else act.reshape(n),
            p_flat, self._params, err, 0, n, _NO_THRESHOLD,
        )  # fmt: skip
        if not ok:
            check_finite("scores", scores_arr, where=obs)
        return err.reshape(shape)

    # ------------------------------------------------------------- statistics
    @property
    def labels_seen(self) -> np.ndarray:
        """Number of labels each tracker has seen."""
        return self._labels.reshape(self.shape).copy()

    @property
    def steps_seen(self) -> np.ndarray:
        """Number of steps each tracker took part in (labelled or not)."""
        return self._steps.reshape(self.shape).copy()

    @property
    def labelled_miscoverage(self) -> np.ndarray:
        """Fraction of labelled steps with score > q (NaN before the first label)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self._errors / np.where(self._labels > 0, self._labels, np.nan)).reshape(self.shape)

    @property
    def weighted_miscoverage(self) -> np.ndarray:
        """(1/T) sum_t obs_t err_t / p_t: unbiased for the miscoverage over ALL steps."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self._weighted_errors / np.where(self._steps > 0, self._steps, np.nan)).reshape(
                self.shape
            )

    def statistics(self) -> dict[str, np.ndarray]:
        return {
            "q": self.q,
            "labels_seen": self.labels_seen,
            "steps_seen": self.steps_seen,
            "labelled_miscoverage": self.labelled_miscoverage,
            "weighted_miscoverage": self.weighted_miscoverage,
        }

    # ----------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to continue exactly: q, q0, counters, window buffers."""
        state = {
            "q": self._q.copy(),
            "q0": self._q0.reshape(self.size).copy(),
            "labels": self._labels.copy(),
            "steps": self._steps.copy(),
            "errors": self._errors.copy(),
            "weighted_errors": self._weighted_errors.copy(),
        }
        if self.window is not None:
            state["window_buffer"] = self._window_buffer.copy()
            state["window_max"] = self._window_max.copy()
            state["window_slot"] = self._istate[_SLOT].copy()
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        expected = {"q", "q0", "labels", "steps", "errors", "weighted_errors"}
        if self.window is not None:
            expected |= {"window_buffer", "window_max", "window_slot"}
        missing = expected - set(state)
        if missing:
            raise KeyError(f"IQT state is missing {sorted(missing)}")
        n = self.size
        shapes = {key: (n,) for key in expected}
        if self.window is not None:
            shapes["window_buffer"] = (self.window, n)
        loaded = {}
        for key in expected:
            value = np.asarray(state[key])
            if value.shape != shapes[key]:
                raise ValueError(f"IQT state {key!r} has shape {value.shape}, expected {shapes[key]}")
            loaded[key] = value
        self._q0 = loaded["q0"].astype(np.float64).reshape(self.shape).copy()
        self._fstate[_Q] = loaded["q"]
        self._fstate[_WEIGHTED_ERRORS] = loaded["weighted_errors"]
        self._istate[_LABELS] = loaded["labels"]
        self._istate[_STEPS] = loaded["steps"]
        self._istate[_ERRORS] = loaded["errors"]
        if self.window is not None:
            self._window_buffer[:] = loaded["window_buffer"]
            self._fstate[_WINDOW_MAX] = loaded["window_max"]
            self._istate[_SLOT] = loaded["window_slot"]

    def __repr__(self) -> str:
        return (
            f"IntermittentQuantileTracker(alpha={self.alpha}, lr={self.lr}, shape={self.shape}, "
            f"window={self.window}, schedule={self.schedule!r})"
        )
