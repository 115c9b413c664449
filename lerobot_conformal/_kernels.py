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
def iqt_step(
    fstate, istate, window_buffer, scores, observed, active, p, params, err_out, start, stop, issued
):
    """One IQT step over flat tracker arrays, in place (see IntermittentQuantileTracker.update).

    The one home of the update rule, also called from observe_chunk below.
    Only trackers start..stop-1 take part (one horizon of a chunk is one contiguous range).
    Returns False, before changing anything, if an observed score is not finite.
    observed/active have size n, or size 0 meaning "all". p has size 1 or n (already clamped).
    issued has size n, or size 0: the quantiles the scores are judged against (err = s >
    issued[i]: the interval as it was issued, for delayed feedback), else the current q.
    params = (alpha, lr, use_window, decay_power). window_buffer is (k, n), slot-major: trackers
    that label together write one contiguous row (tracker-major cost a cache miss per tracker,
    ~2x slower for 2800 trackers; the rescans it would speed up are rare); istate[_SLOT] is each tracker's next write slot (a wrapped
    counter: cheaper than a modulo per tracker). Row views are taken once, outside the loop.
    """
    all_observed = observed.shape[0] == 0
    all_active = active.shape[0] == 0
    use_issued = issued.shape[0] > 0
    for i in range(start, stop):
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
    for i in range(start, stop):
        if all_active or active[i]:
            steps[i] += 1
        if not (all_observed or observed[i]):
            err_out[i] = False
            continue
        s = scores[i]
        err = s > (issued[i] if use_issued else q[i])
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
def _update_stays_finite(fstate, params, score, p, i):
    """Whether tracker i can take `score` at probability p and keep a finite q: the score,
    the largest step its window could give, and q after it."""
    if not np.isfinite(score):
        return False
    scale = max(fstate[_WINDOW_MAX, i], abs(score)) if params[2] != 0.0 else 1.0
    step = params[1] * scale / p
    return np.isfinite(step) and np.isfinite(fstate[_Q, i] + step) and np.isfinite(fstate[_Q, i] - step)


@njit(cache=True, nogil=True)
def observe_chunk(
    signed_f, signed_i, signed_wb, signed_params, norm_f, norm_i, norm_wb, norm_params,
    history_pred, history_sigma, history_step, history_rows, history_q_signed, history_q_norm, step, label, has_label,
    signed_dims, norm_group_of_dim, p, signed_scores, signed_err, norm_scores, norm_err, verified, signed_issued, norm_issued,
):  # fmt: skip
    """Score one label against every recorded chunk that predicted its step, then run the
    IQT step on the trackers of the horizons they predicted it at, in one compiled call.

    The chunk recorded in history slot k at step history_step[k] predicted step `step` at
    horizon step - history_step[k] (if below history_rows[k]). Signed trackers are flat
    (H, S, 2) [hi, lo], norm trackers flat (H, G), so one horizon's trackers are one
    contiguous range and only the verified ranges are touched (a queue-based policy verifies
    one horizon per step). Each verified horizon is judged against the quantiles that slot's
    chunk was issued with (history_q_*[slot], copied when it was recorded), not the current
    ones: the interval the user saw then is what the label verifies. The verified (slot, horizon) pairs go to verified[:m]; returns m,
    or -1, having changed no tracker, when a score is not finite. Without a label the
    verified trackers only count the step.
    """
    n_signed = signed_dims.shape[0]
    n_groups = norm_f.shape[1] // history_pred.shape[1]
    every = np.zeros(0, dtype=np.bool_)  # "all" for iqt_step's masks
    m = 0
    for k in range(history_step.shape[0]):
        h = step - history_step[k]
        if 0 <= h < history_rows[k]:
            verified[m, 0] = k
            verified[m, 1] = h
            m += 1
    if has_label:
        observed_signed, observed_norm = every, every
    else:
        observed_signed = np.zeros(signed_scores.shape[0], dtype=np.bool_)
        observed_norm = np.zeros(norm_scores.shape[0], dtype=np.bool_)
    n_horizons = history_pred.shape[1]
    is_verified = np.zeros(n_horizons + 1, dtype=np.bool_)  # one past the end stops the last run
    for r in range(m):
        slot, h = verified[r, 0], verified[r, 1]
        is_verified[h] = True
        if not has_label:
            continue
        lo, glo = h * 2 * n_signed, h * n_groups
        for i in range(lo, lo + 2 * n_signed):
            signed_issued[i] = history_q_signed[slot, i]
        for i in range(glo, glo + n_groups):
            norm_issued[i] = history_q_norm[slot, i]
        for j in range(n_signed):
            d = signed_dims[j]
            residual = (label[d] - history_pred[slot, h, d]) / history_sigma[slot, h, d]
            signed_scores[lo + 2 * j] = residual
            signed_scores[lo + 2 * j + 1] = -residual
        for g in range(n_groups):
            norm_scores[glo + g] = 0.0
        for d in range(label.shape[0]):
            g = norm_group_of_dim[d]
            if g >= 0:
                residual = (label[d] - history_pred[slot, h, d]) / history_sigma[slot, h, d]
                norm_scores[glo + g] += residual * residual
        for g in range(n_groups):
            norm_scores[glo + g] = np.sqrt(norm_scores[glo + g])
    # Every score of every verified horizon must be finite before any tracker moves (a
    # finite label can still overflow, e.g. 1e308 - (-1e308)): -1 tells the caller to refuse.
    # The step must stay finite too: a huge finite score at a tiny p overflows lr * B / p.
    if has_label:
        for h in range(n_horizons):
            if is_verified[h]:
                for i in range(h * 2 * n_signed, (h + 1) * 2 * n_signed):
                    if not _update_stays_finite(signed_f, signed_params, signed_scores[i], p[0], i):
                        return -1
                for i in range(h * n_groups, (h + 1) * n_groups):
                    if not _update_stays_finite(norm_f, norm_params, norm_scores[i], p[0], i):
                        return -1
    # One IQT call per run of consecutive verified horizons (their trackers are contiguous):
    # a policy predicting every step verifies horizons 0..m-1, a single run.
    run_start = -1
    for h in range(n_horizons + 1):
        if is_verified[h] and run_start < 0:
            run_start = h
        elif not is_verified[h] and run_start >= 0:
            lo, hi = run_start * 2 * n_signed, h * 2 * n_signed
            glo, ghi = run_start * n_groups, h * n_groups
            iqt_step(
                signed_f,
                signed_i,
                signed_wb,
                signed_scores,
                observed_signed,
                every,
                p,
                signed_params,
                signed_err,
                lo,
                hi,
                signed_issued,
            )
            iqt_step(
                norm_f,
                norm_i,
                norm_wb,
                norm_scores,
                observed_norm,
                every,
                p,
                norm_params,
                norm_err,
                glo,
                ghi,
                norm_issued,
            )
            run_start = -1
    return m


@njit(cache=True, nogil=True)
def chunk_uncertainty(q_signed, q_norm, signed_group, norm_group, group_size, selected, start, stop, use_max):
    """u_t from the quantiles of horizons start..stop-1: per group and horizon the interval
    width (a signed group: mean over its dims of max(q_hi, 0) + max(q_lo, 0); a norm group:
    the ball's diameter 2 max(q, 0)), then the mean or max over the selected groups.

    q_signed is flat (H, S, 2), q_norm flat (H, G_norm); signed_group / norm_group give each
    signed dim's / norm tracker's group index, group_size the dims per group.
    """
    n_signed = signed_group.shape[0]
    n_norm = norm_group.shape[0]
    n_groups = group_size.shape[0]
    widths = np.zeros(n_groups)
    total = 0.0
    best = -np.inf
    count = 0
    for h in range(start, stop):
        widths[:] = 0.0
        for j in range(n_signed):
            base = (h * n_signed + j) * 2
            widths[signed_group[j]] += max(q_signed[base], 0.0) + max(q_signed[base + 1], 0.0)
        for j in range(n_norm):
            widths[norm_group[j]] += 2.0 * max(q_norm[h * n_norm + j], 0.0)
        for g in range(n_groups):
            if selected[g]:
                w = widths[g] / group_size[g] if group_size[g] > 0 else widths[g]
                total += w
                best = max(best, w)
                count += 1
    if use_max:
        return best
    return total / count if count else 0.0
