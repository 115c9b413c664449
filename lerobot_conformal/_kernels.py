"""Compiled inner loops (numba) of IQT and of chunk intervals.

Both kernels live in this one file on purpose: numba's on-disk cache is invalidated by the
source file's timestamp, so a kernel that calls a kernel from another file can keep running
stale machine code of it after that file changes. Keep every @njit function here.

On these machines a numpy call costs 1.5-4 us whatever the array size: an IQT update written
as ~20 numpy calls took ~80 us for 100 x 14 trackers against a 30 us goal, and torch's
per-op overhead is larger still. `scripts/bench_iqt.py` measures the compiled version.
"""

import numpy as np
from numba import njit

# Rows of the state matrices the compiled step works on (few arguments: numba's dispatch
# cost grows with each one).
_Q, _WEIGHTED_ERRORS, _WINDOW_MAX = 0, 1, 2  # float state rows
_LABELS, _STEPS, _ERRORS, _SLOT = 0, 1, 2, 3  # integer state rows


@njit(cache=True, nogil=True)
def iqt_step(fstate, istate, window_buffer, scores, observed, active, p, params, err_out):
    """One IQT step over flat tracker arrays, in place (see IntermittentQuantileTracker.update).

    The one home of the update rule, also called from observe_chunk below.
    Returns False, before changing anything, if an observed score is not finite.
    observed/active have size n, or size 0 meaning "all". p has size 1 or n (already clamped).
    params = (alpha, lr, use_window, decay_power). window_buffer is (k, n), slot-major: trackers
    that label together write one contiguous row (tracker-major cost a cache miss per tracker,
    ~2x slower for 2800 trackers; the rescans it would speed up are rare); istate[_SLOT] is each tracker's next write slot (a wrapped
    counter: cheaper than a modulo per tracker). Row views are taken once, outside the loop.
    """
    n = scores.shape[0]
    all_observed = observed.shape[0] == 0
    all_active = active.shape[0] == 0
    for i in range(n):
        if (all_observed or observed[i]) and not np.isfinite(scores[i]):
            return False
    alpha, lr, use_window, decay_power = params[0], params[1], params[2] != 0.0, params[3]
    k = window_buffer.shape[0]
    scalar_p = p.shape[0] == 1
    scalar_weight = 1.0 / p[0]
    q = fstate[_Q]
    weighted_errors = fstate[_WEIGHTED_ERRORS]
    window_max = fstate[_WINDOW_MAX]
    labels, steps, errors, slots = istate[_LABELS], istate[_STEPS], istate[_ERRORS], istate[_SLOT]
    for i in range(n):
        if all_active or active[i]:
            steps[i] += 1
        if not (all_observed or observed[i]):
            err_out[i] = False
            continue
        s = scores[i]
        err = s > q[i]
        labels[i] += 1
        if use_window:
            magnitude = abs(s)
            slot = slots[i]
            slots[i] = slot + 1 if slot + 1 < k else 0
            leaving = window_buffer[slot, i]
            window_buffer[slot, i] = magnitude
            if magnitude >= window_max[i]:
                window_max[i] = magnitude
            elif leaving >= window_max[i]:
                # The max just left the window: rescan this tracker's k slots.
                best = 0.0
                for j in range(k):
                    if window_buffer[j, i] > best:
                        best = window_buffer[j, i]
                window_max[i] = best
            gamma = lr * window_max[i]
        else:
            gamma = lr
        if decay_power != 0.0:
            gamma *= labels[i] ** (-decay_power)
        weight = scalar_weight if scalar_p else 1.0 / p[i]
        q[i] += gamma * weight * ((1.0 if err else 0.0) - alpha)
        if err:
            errors[i] += 1
            weighted_errors[i] += weight
        err_out[i] = err
    return True


@njit(cache=True, nogil=True)
def observe_chunk(
    signed_f, signed_i, signed_wb, signed_params, norm_f, norm_i, norm_wb, norm_params,
    history_pred, history_sigma, slots, horizons, label, has_label, signed_dims, norm_group_of_dim,
    p, signed_scores, signed_active, signed_err, norm_scores, norm_active, norm_err,
):  # fmt: skip
    """Score one label against every recorded chunk that predicted its step, then run the
    IQT step on the trackers of the horizons they predicted it at, in one compiled call.

    Signed trackers are flat (H, S, 2) [hi, lo], norm trackers flat (H, G); the score and
    mask buffers are theirs, reused between calls.
    """
    n_signed = signed_dims.shape[0]
    n_groups = norm_group_of_dim.max() + 1 if norm_group_of_dim.shape[0] else 0
    signed_active[:] = False
    norm_active[:] = False
    for r in range(slots.shape[0]):
        slot, h = slots[r], horizons[r]
        for j in range(n_signed):
            base = (h * n_signed + j) * 2
            signed_active[base] = True
            signed_active[base + 1] = True
            if has_label:
                d = signed_dims[j]
                residual = (label[d] - history_pred[slot, h, d]) / history_sigma[slot, h, d]
                signed_scores[base] = residual
                signed_scores[base + 1] = -residual
        for g in range(n_groups):
            norm_active[h * n_groups + g] = True
            norm_scores[h * n_groups + g] = 0.0
        if has_label:
            for d in range(label.shape[0]):
                g = norm_group_of_dim[d]
                if g >= 0:
                    residual = (label[d] - history_pred[slot, h, d]) / history_sigma[slot, h, d]
                    norm_scores[h * n_groups + g] += residual * residual
    if has_label:
        for r in range(slots.shape[0]):
            for g in range(n_groups):
                i = horizons[r] * n_groups + g
                norm_scores[i] = np.sqrt(norm_scores[i])
        iqt_step(signed_f, signed_i, signed_wb, signed_scores, signed_active, signed_active, p, signed_params, signed_err)
        iqt_step(norm_f, norm_i, norm_wb, norm_scores, norm_active, norm_active, p, norm_params, norm_err)
    else:
        none = np.zeros(signed_active.shape[0], dtype=np.bool_)
        iqt_step(signed_f, signed_i, signed_wb, signed_scores, none, signed_active, p, signed_params, signed_err)
        none = np.zeros(norm_active.shape[0], dtype=np.bool_)
        iqt_step(norm_f, norm_i, norm_wb, norm_scores, none, norm_active, p, norm_params, norm_err)
