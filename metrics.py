"""The paper's offline metrics (Sec. 3.2): future-phase accuracy, macro-F1, transition type and
timing, joint-action MAE, cross-phase MAE, hand-command accuracy, means and spreads over seeds.

Pure numpy functions of arrays; evaluate.py (the tables), train_planner.py (its validation
accuracy) and simulate.py read them from here.

Usage:
    phase_metrics(z, p, valid, K=4)["macro_f1"]; action_metrics(a_pred, a_gt, z, valid)["joint_mae"]

Inputs are arrays over N evaluation windows and H positions (H = 16 in the paper), in the index
convention of data.py (position h = 1..H of the window at frame t holds frame t+h-1):

    z      (N, H)      int    ground-truth phase labels, K phases (data.PHASES)
    p      (N, H, K)   float  predicted phase probabilities, or predicted labels z_hat (N, H) int
    valid  (N, H)      bool   positions past the episode end are invalid and are NEVER counted
    full   (N,)        bool   all H positions inside the episode; metrics use full windows only
    a_pred, a_gt (N, H, d_a)  actions in UNNORMALIZED units: joint targets in radians and,
                              at dimension `hand` (default the last; None = no hand), the
                              binary hand command in {0, 1}

Notation: V = {(n, h) : valid[n, h]}, [.] = 1 if true else 0, |S| = size of S.
When `full` is given, only the windows with full[n] enter any metric (n runs over full windows).
z_hat[n, h] = argmax_k p[n, h, k]; ties go to the lowest phase index (numpy argmax).

  accuracy          = (1/|V|) sum_{(n,h) in V} [z_hat[n,h] = z[n,h]]
  accuracy_per_h[h] = sum_n valid[n,h] [z_hat[n,h] = z[n,h]] / sum_n valid[n,h]
                      (NaN at a position h that no window holds validly)
  F1_k              = 2 TP_k / (2 TP_k + FP_k + FN_k), counted over V
  macro_f1          = mean of F1_k over the classes k present in z or z_hat on V
                      (a class only predicted scores F1 = 0 and so penalizes false alarms;
                      a class absent from both is 0/0 and is skipped; sklearn's default)
  confusion[i, j]   = |{(n,h) in V : z[n,h] = i, z_hat[n,h] = j}|

  Transitions of a sequence s over the valid positions of one window: collapse runs of equal
  labels; each change s_{h-1} != s_h gives a transition (s_{h-1} -> s_h) at boundary position h
  (the first position of the new phase).
  W_cross             = windows whose ground-truth transition list is not empty
  transition_type_acc = (1/|W_cross|) sum_{n in W_cross} [types(z_hat_n) = types(z_n)]
                        (the whole ordered list of (from -> to) pairs must match exactly)
  timing_error        = mean over windows n of W_cross with matching types of
                        (1/m_n) sum_{i=1..m_n} |b_i(z_hat_n) - b_i(z_n)|   (in steps)
                        with m_n transitions and b_i the i-th boundary position;
                        timing_windows = the number of windows used
  timing_coverage     = timing_windows / |W_cross|: the share of W_cross the timing error is measured on
  W_all                         = windows with at least one valid position (every full window)
  transition_type_accuracy_all  = (1/|W_all|) sum_{n in W_all} [types(z_hat_n) = types(z_n)]
                        the same match over every window, the empty list ("none") being a type too:
                        a predicted boundary in a single-phase window is a miss, and so is a
                        missed boundary in a W_cross window; on W_cross alone it is transition_type_acc

  J                = the joint dimensions: every action dimension but `hand` (7 here)
  joint_mae        = (1/(|J||V|)) sum_{(n,h) in V} sum_{j in J} |a_pred[n,h,j] - a_gt[n,h,j]|   (rad)
  cross_phase_mae  = the same over the windows whose GROUND-TRUTH labels on V hold > 1 phase
                     (never decided from predictions)
  hand_accuracy    = (1/|V|) sum_{(n,h) in V} [(a_pred[n,h,hand] > 0.5) = (a_gt[n,h,hand] > 0.5)]

  Over seeds s = 1..S: mean = (1/S) sum_s x_s, spread = sqrt(sum_s (x_s - mean)^2 / (S - 1))
  (sample std, ddof = 1; 0 for a single seed). evaluate.py also pools the S x D results of S
  seeds and D flow-noise draws: the same formulas over the S * D values x_{s,d}.
"""

from __future__ import annotations

import numpy as np


def to_labels(p_or_labels) -> np.ndarray:
    """(N, H, K) probabilities -> (N, H) labels by argmax (ties: lowest index); labels pass through."""
    x = np.asarray(p_or_labels)
    return x.argmax(-1) if x.ndim == 3 else x.astype(np.int64)


def phase_accuracy(z, z_hat, valid) -> tuple[float, np.ndarray]:
    """Mean of [z_hat = z] over valid positions, and the same per horizon h = 1..H ((H,), NaN if empty)."""
    z, z_hat, valid = np.asarray(z), np.asarray(z_hat), np.asarray(valid, bool)
    hit = (z == z_hat) & valid  # (N, H)
    n_valid = valid.sum(0)  # (H,)
    overall = hit.sum() / valid.sum() if valid.any() else np.nan
    per_h = np.where(n_valid > 0, hit.sum(0) / np.maximum(n_valid, 1), np.nan)  # (H,)
    return float(overall), per_h


def confusion_matrix(z, z_hat, valid, K: int) -> np.ndarray:
    """(K, K) counts over valid positions: row = ground truth, column = prediction."""
    valid = np.asarray(valid, bool)
    cm = np.zeros((K, K), np.int64)
    np.add.at(cm, (np.asarray(z)[valid], np.asarray(z_hat)[valid]), 1)
    return cm


def macro_f1(z, z_hat, valid, K: int) -> tuple[float, np.ndarray]:
    """Macro-F1 over the classes present in z or z_hat (valid positions), and F1 per class ((K,), NaN if absent)."""
    cm = confusion_matrix(z, z_hat, valid, K)
    tp = np.diag(cm).astype(float)  # (K,)
    fp, fn = cm.sum(0) - tp, cm.sum(1) - tp  # predicted-but-wrong, missed
    denom = 2 * tp + fp + fn  # 0 only when k is absent from both
    f1 = np.full(K, np.nan)
    f1[denom > 0] = 2 * tp[denom > 0] / denom[denom > 0]
    return (float(np.nanmean(f1)) if (denom > 0).any() else np.nan), f1


def transitions(labels, valid) -> list[tuple[int, int, int]]:
    """(from, to, boundary position h) for each change of label over one window's valid positions."""
    h = np.flatnonzero(np.asarray(valid, bool))  # valid positions, 0-based
    s = np.asarray(labels)[h]
    change = np.flatnonzero(s[1:] != s[:-1]) + 1  # index of the new run's start
    return [(int(s[i - 1]), int(s[i]), int(h[i]) + 1) for i in change]  # 1-based position h


def transition_metrics(z, z_hat, valid) -> dict:
    """Transition-type accuracy over ground-truth-crossing windows (W_cross) and over all windows
    (W_all, "none" = no boundary), and the timing error where the types match, with its coverage."""
    type_hits, all_hits, errors = [], [], []
    for zn, pn, vn in zip(np.asarray(z), np.asarray(z_hat), np.asarray(valid, bool)):
        if not vn.any():  # no valid position: not a window of any metric
            continue
        true, pred = transitions(zn, vn), transitions(pn, vn)
        match = [(a, b) for a, b, _ in true] == [(a, b) for a, b, _ in pred]  # [] == [] for "none"
        all_hits.append(match)
        if not true:  # no boundary: only in W_all
            continue
        type_hits.append(match)
        if match:
            errors.append(np.mean([abs(bp - bt) for (_, _, bt), (_, _, bp) in zip(true, pred)]))
    return {
        "transition_type_accuracy": float(np.mean(type_hits)) if type_hits else np.nan,
        "transition_windows": len(type_hits),
        "transition_timing_error": float(np.mean(errors)) if errors else np.nan,
        "timing_windows": len(errors),
        "timing_coverage": len(errors) / len(type_hits) if type_hits else np.nan,
        "transition_type_accuracy_all": float(np.mean(all_hits)) if all_hits else np.nan,
        "transition_windows_all": len(all_hits),
    }


def cross_phase(z, valid) -> np.ndarray:
    """(N,) bool: the window's ground-truth labels on its valid positions hold more than one phase."""
    z, valid = np.asarray(z), np.asarray(valid, bool)
    first = z[np.arange(len(z)), valid.argmax(1)]  # (N,) label at the first valid position
    return ((z != first[:, None]) & valid).any(1)


def joint_dims(d_a: int, hand: int | None = -1):
    """The joint dimensions J of a d_a-wide action: all but `hand` (a slice when hand is the last)."""
    if hand is None:
        return slice(0, d_a)
    hand %= d_a
    return slice(0, hand) if hand == d_a - 1 else [j for j in range(d_a) if j != hand]


def joint_mae(a_pred, a_gt, valid, hand: int | None = -1) -> float:
    """Mean |a_pred - a_gt| over the joint dimensions and valid positions, in the inputs' units
    (radians). The inputs must already be unnormalized; nothing here rescales them."""
    valid, a_pred, a_gt = np.asarray(valid, bool), np.asarray(a_pred, float), np.asarray(a_gt, float)
    J = joint_dims(a_pred.shape[-1], hand)
    err = np.abs(a_pred[..., J] - a_gt[..., J])  # (N, H, |J|)
    return float(err[valid].mean()) if valid.any() else np.nan


def hand_accuracy(a_pred, a_gt, valid, hand: int | None = -1) -> float:
    """Mean of [(pred_hand > 0.5) = (gt_hand > 0.5)] over valid positions (NaN without a hand)."""
    valid = np.asarray(valid, bool)
    if hand is None:
        return np.nan
    same = (np.asarray(a_pred)[..., hand] > 0.5) == (np.asarray(a_gt)[..., hand] > 0.5)  # (N, H)
    return float(same[valid].mean()) if valid.any() else np.nan


def mean_and_spread(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for one value) of a metric over seeds."""
    v = np.asarray(values, float)
    spread = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return float(v.mean()), spread


def _select(full, *arrays):
    """Keep only the full windows when a `full` (N,) flag is given."""
    if full is None:
        return arrays
    keep = np.asarray(full, bool)
    return tuple(np.asarray(a)[keep] for a in arrays)


def phase_metrics(z, p_or_labels, valid, K: int, full=None) -> dict:
    """All future-phase metrics of one model over K phases; only full windows when `full` is given."""
    z, z_hat, valid = _select(full, np.asarray(z), to_labels(p_or_labels), np.asarray(valid, bool))
    acc, acc_h = phase_accuracy(z, z_hat, valid)
    f1, f1_k = macro_f1(z, z_hat, valid, K)
    return {
        "accuracy": acc,
        "accuracy_per_h": acc_h,
        "macro_f1": f1,
        "f1_per_class": f1_k,
        **transition_metrics(z, z_hat, valid),
        "confusion": confusion_matrix(z, z_hat, valid, K),
        "windows": len(z),
    }


def action_metrics(a_pred, a_gt, z, valid, full=None, hand: int | None = -1) -> dict:
    """Joint MAE (overall, cross-phase) and hand accuracy; only full windows when `full` is given."""
    a_pred, a_gt, z, valid = _select(full, a_pred, a_gt, z, np.asarray(valid, bool))
    cross = cross_phase(z, valid)  # (N,) from ground truth only
    return {
        "joint_mae": joint_mae(a_pred, a_gt, valid, hand),
        "cross_phase_joint_mae": joint_mae(a_pred[cross], a_gt[cross], valid[cross], hand),
        "hand_accuracy": hand_accuracy(a_pred, a_gt, valid, hand),
        "windows": len(z),
        "cross_phase_windows": int(cross.sum()),
    }
