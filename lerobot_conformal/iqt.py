"""Intermittent Quantile Tracking (IQT): online quantiles calibrated from sparse labels.

This module is the numerical core of ConformalDAgger (ALGORITHM.md sec. 3) and imports
nothing from lerobot. One `IntermittentQuantileTracker` holds an array of independent
trackers; each keeps a quantile q of its score stream and moves it only when a label
arrives, by a step divided by the probability p that the label would arrive:

    err_t   = 1{ s_t > q_t }                         (only where labelled)
    q_{t+1} = q_t + gamma_t / p_t * (err_t - alpha)

Dividing by p_t makes the expected update equal to the full-feedback one, so long-run
miscoverage stays at alpha over *all* steps, even when labels are rare or arrive more often
when the score is large (a robot asking for help when unsure).

The per-step update is one compiled loop (numba): on these machines a numpy ufunc call costs
1.5-4 microseconds whatever the array size, and an update written as ~20 numpy calls took
~80 us for 100 x 14 trackers against a 30 us goal; torch's per-op overhead is larger still.
Input checks stay in Python. `scripts/bench_iqt.py` measures it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

SCHEDULES = ("constant", "decaying")
_NONE = np.zeros(0, dtype=np.bool_)  # "no mask" for the compiled step


# Rows of the state matrices the compiled step works on (few arguments: numba's dispatch
# cost grows with each one).
_Q, _WEIGHTED_ERRORS, _WINDOW_MAX = 0, 1, 2  # float state rows
_LABELS, _STEPS, _ERRORS = 0, 1, 2  # integer state rows


@njit(cache=True, nogil=True)
def _iqt_step(fstate, istate, window_buffer, scores, observed, active, p, params, err_out):
    """One IQT step over flat tracker arrays, in place (see IntermittentQuantileTracker.update).

    Returns False, before changing anything, if an observed score is not finite.
    observed/active have size n, or size 0 meaning "all". p has size 1 or n (already clamped).
    params = (alpha, lr, use_window, decay_power). window_buffer is (n, k), tracker-major so a
    rescan reads contiguous memory; a tracker's m-th label goes to slot (m - 1) % k.
    """
    n = scores.shape[0]
    all_observed = observed.shape[0] == 0
    all_active = active.shape[0] == 0
    for i in range(n):
        if (all_observed or observed[i]) and not np.isfinite(scores[i]):
            return False
    alpha, lr, use_window, decay_power = params[0], params[1], params[2] != 0.0, params[3]
    k = window_buffer.shape[1]
    q = fstate[_Q]
    window_max = fstate[_WINDOW_MAX]
    for i in range(n):
        if all_active or active[i]:
            istate[_STEPS, i] += 1
        if not (all_observed or observed[i]):
            err_out[i] = False
            continue
        s = scores[i]
        err = s > q[i]
        istate[_LABELS, i] += 1
        m = istate[_LABELS, i]
        if use_window:
            magnitude = abs(s)
            slot = (m - 1) % k
            leaving = window_buffer[i, slot]
            window_buffer[i, slot] = magnitude
            if magnitude >= window_max[i]:
                window_max[i] = magnitude
            elif leaving >= window_max[i]:
                # The max just left the window: rescan this tracker's k slots.
                best = 0.0
                for j in range(k):
                    if window_buffer[i, j] > best:
                        best = window_buffer[i, j]
                window_max[i] = best
            gamma = lr * window_max[i]
        else:
            gamma = lr
        if decay_power != 0.0:
            gamma *= m ** (-decay_power)
        weight = 1.0 / (p[0] if p.shape[0] == 1 else p[i])
        q[i] += gamma * weight * ((1.0 if err else 0.0) - alpha)
        if err:
            istate[_ERRORS, i] += 1
            fstate[_WEIGHTED_ERRORS, i] += weight
        err_out[i] = err
    return True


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
        self._istate = np.zeros((3, n), dtype=np.int64)  # labels, steps, errors (labelled)
        # Ring buffer of the last k |scores| per tracker (a 1-slot placeholder without a
        # window, so the compiled step has one signature).
        self._window_buffer = np.zeros((n, self.window or 1), dtype=np.float64)
        self._params = np.array(
            [self.alpha, self.lr, float(self.window is not None), 0.5 + self.decay_eps if self.schedule == "decaying" else 0.0]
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
        scores_arr = np.ascontiguousarray(as_exact_shape("scores", scores, shape))
        if isinstance(p, (float, int)) and not isinstance(p, bool):
            if not 0.0 < p <= 1.0:  # also rejects NaN
                raise ValueError(f"p must be in (0, 1], got {p}")
            p_flat = np.array([max(float(p), self.p_min)])
        else:
            p_arr = np.asarray(p, dtype=np.float64)
            if p_arr.ndim and p_arr.shape != shape:
                raise ValueError(f"p has shape {p_arr.shape}, expected {shape} (the trackers' shape)")
            p_ok = (p_arr > 0.0) & (p_arr <= 1.0)
            if not np.all(p_ok):
                bad = _describe_bad_entries(~np.broadcast_to(p_ok, shape), np.broadcast_to(p_arr, shape))
                raise ValueError(f"p must be in (0, 1], got {bad}")
            p_flat = np.maximum(p_arr, self.p_min).reshape(-1)
        obs = None if observed is None else np.ascontiguousarray(as_exact_shape("observed", observed, shape, dtype=bool))
        act = None if active is None else np.ascontiguousarray(as_exact_shape("active", active, shape, dtype=bool))
        if act is not None:
            if obs is None:
                obs = act
            elif np.any(obs & ~act):
                raise ValueError("observed must be a subset of active: a label for an inactive tracker")
        # From here on the state changes, in one compiled loop (which first checks that
        # every observed score is finite, and changes nothing if not).
        n = self.size
        err = np.empty(n, dtype=np.bool_)
        ok = _iqt_step(
            self._fstate, self._istate, self._window_buffer, scores_arr.reshape(n),
            _NONE if obs is None else obs.reshape(n), _NONE if act is None else act.reshape(n),
            p_flat, self._params, err,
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
            return (self._weighted_errors / np.where(self._steps > 0, self._steps, np.nan)).reshape(self.shape)

    def statistics(self) -> dict[str, np.ndarray]:
        return {
            "q": self.q,
            "labels_seen": self.labels_seen,
            "steps_seen": self.steps_seen,
            "labelled_miscoverage": self.labelled_miscoverage,
            "weighted_miscoverage": self.weighted_miscoverage,
        }

    # ----------------------------------------------------------- persistence
    def config_dict(self) -> dict[str, Any]:
        return {
            "alpha": self.alpha,
            "lr": self.lr,
            "shape": list(self.shape),
            "window": self.window,
            "p_min": self.p_min,
            "schedule": self.schedule,
            "decay_eps": self.decay_eps,
        }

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
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        expected = {"q", "q0", "labels", "steps", "errors", "weighted_errors"}
        if self.window is not None:
            expected |= {"window_buffer", "window_max"}
        missing = expected - set(state)
        if missing:
            raise KeyError(f"IQT state is missing {sorted(missing)}")
        n = self.size
        shapes = {key: (n,) for key in expected}
        if self.window is not None:
            shapes["window_buffer"] = (n, self.window)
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

    def __repr__(self) -> str:
        return (
            f"IntermittentQuantileTracker(alpha={self.alpha}, lr={self.lr}, shape={self.shape}, "
            f"window={self.window}, schedule={self.schedule!r})"
        )
