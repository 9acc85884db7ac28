"""Offline metrics (metrics.py, paper Sec. 3.2): hand-made windows with hand-worked answers."""

import numpy as np
import pytest

import metrics as ev

W, A, R, H_ = 0, 1, 2, 3  # WAIT, ACT, RELEASE, RETURN_HOME
T, F = True, False


def same(x, y):
    """Equal metric values (floats with NaN, arrays, ints)."""
    return np.array_equal(np.asarray(x, float), np.asarray(y, float), equal_nan=True)


def test_argmax_ties_go_to_the_lowest_phase_index():
    p = np.array(
        [
            [
                [0.4, 0.4, 0.1, 0.1],  # tie WAIT/ACT     -> WAIT (0)
                [0.1, 0.45, 0.45, 0.0],  # tie ACT/RELEASE  -> ACT (1)
                [0.25, 0.25, 0.25, 0.25],
            ]
        ]
    )  # four-way tie     -> WAIT (0)
    assert ev.to_labels(p).tolist() == [[W, A, W]]
    z, valid = np.array([[W, A, W]]), np.ones((1, 3), bool)
    assert ev.phase_metrics(z, p, valid, K=4)["accuracy"] == 1.0  # probabilities == labels path
    assert same(
        ev.phase_metrics(z, p, valid, K=4)["f1_per_class"],
        ev.phase_metrics(z, ev.to_labels(p), valid, K=4)["f1_per_class"],
    )


def test_accuracy_overall_and_per_horizon():
    z = np.zeros((3, 4), int)
    z_hat = np.array([[W, W, W, A], [W, W, A, A], [W, A, W, W]])
    valid = np.array([[T, T, T, T], [T, T, T, T], [T, T, F, F]])
    acc, per_h = ev.phase_accuracy(z, z_hat, valid)
    # hits on valid positions: 3 + 2 + 1 = 6 of 10
    assert acc == pytest.approx(0.6)
    # h=1: 3/3; h=2: w3 wrong -> 2/3; h=3: w2 wrong, w3 invalid -> 1/2; h=4: both valid wrong -> 0/2
    np.testing.assert_allclose(per_h, [1, 2 / 3, 0.5, 0.0])
    _, per_h = ev.phase_accuracy(z[2:], z_hat[2:], valid[2:])
    assert np.isnan(per_h[2:]).all() and per_h[0] == 1.0  # no valid window at h = 3, 4


def test_macro_f1_on_a_small_confusion():
    z = np.array([[W, W, W, A, A, R]])
    z_hat = np.array([[W, W, A, A, H_, R]])
    valid = np.ones((1, 6), bool)
    cm = ev.confusion_matrix(z, z_hat, valid, 4)
    assert cm.tolist() == [[2, 1, 0, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 0]]
    f1, f1_k = ev.macro_f1(z, z_hat, valid, 4)
    # F1_W = 2*2/(4+0+1) = 0.8; F1_A = 2/(2+1+1) = 0.5; F1_R = 1; F1_H = 0/(0+1+0) = 0 (only predicted)
    np.testing.assert_allclose(f1_k, [0.8, 0.5, 1.0, 0.0])
    assert f1 == pytest.approx(0.575)  # (0.8+0.5+1+0)/4, not 2.3/3 (GT-only)
    # classes absent from both are skipped: F1_W = F1_A = 2/3 -> 2/3 (counting R, H as 0 gives 1/3)
    f1, f1_k = ev.macro_f1(np.array([[W, W, A]]), np.array([[W, A, A]]), np.ones((1, 3), bool), 4)
    assert f1 == pytest.approx(2 / 3) and np.isnan(f1_k[2:]).all()


def test_transition_type_accuracy_and_timing():
    z = np.array(
        [
            [W, W, A, A, R, R],  # 1: two transitions, predicted exactly      -> hit, error 0
            [W, W, W, W, W, W],  # 2: no transition in GT                     -> excluded
            [W, W, A, A, A, A],  # 3: W->A at h=3, predicted at h=4           -> hit, error 1
            [A, A, A, R, R, R],  # 4: A->R predicted as A->RETURN_HOME        -> miss
            [W, W, A, A, R, R],
        ]
    )  # 5: boundaries 3, 5 predicted at 2, 6        -> hit, error 1
    z_hat = np.array(
        [[W, W, A, A, R, R], [W, A, A, A, A, A], [W, W, W, A, A, A], [A, A, A, H_, H_, H_], [W, A, A, A, A, R]]
    )
    valid = np.ones((5, 6), bool)
    assert ev.transitions(z[0], valid[0]) == [(W, A, 3), (A, R, 5)]
    m = ev.transition_metrics(z, z_hat, valid)
    assert m["transition_windows"] == 4  # window 2 excluded
    assert m["transition_type_accuracy"] == pytest.approx(3 / 4)  # 1, 3, 5 hit; 4 misses
    assert m["timing_windows"] == 3
    assert m["transition_timing_error"] == pytest.approx(2 / 3)  # mean of 0, 1, (1+1)/2
    # an extra predicted transition is a wrong type sequence too
    extra = ev.transition_metrics(z[2:3], np.array([[W, W, A, R, A, A]]), valid[2:3])
    assert extra["transition_type_accuracy"] == 0.0 and np.isnan(extra["transition_timing_error"])


def test_transition_type_accuracy_over_all_windows():
    """A window in one phase enters only the all-windows figure: a predicted boundary there is a miss."""
    z = np.array(
        [
            [W, W, W, W],  # 1: one phase, a boundary predicted          -> all: miss; not in W_cross
            [A, A, A, A],  # 2: one phase, none predicted ("none" = "none") -> all: hit; not in W_cross
            [W, W, A, A],  # 3: W->A, no boundary predicted             -> miss in both
            [W, A, A, A],  # 4: W->A, predicted one step late           -> hit in both
            [W, A, R, R],  # 5: W->A->R, only the first boundary predicted -> miss in both
            [W, A, R, R],  # 6: no valid position                       -> in neither
        ]
    )
    z_hat = np.array([[W, W, A, A], [A, A, A, A], [W, W, W, W], [W, W, A, A], [W, A, A, A], [W, W, W, W]])
    valid = np.ones((6, 4), bool)
    valid[5] = F
    m = ev.transition_metrics(z, z_hat, valid)
    assert m["transition_windows_all"] == 5 and m["transition_type_accuracy_all"] == pytest.approx(2 / 5)
    assert m["transition_windows"] == 3 and m["transition_type_accuracy"] == pytest.approx(1 / 3)
    # window 1's false boundary moves the all-windows figure only; the cross-phase keys stay as they were
    fixed = z_hat.copy()
    fixed[0] = W
    m2 = ev.transition_metrics(z, fixed, valid)
    assert m2["transition_type_accuracy_all"] == pytest.approx(3 / 5)
    assert all(m2[k] == m[k] for k in m if not k.endswith("_all"))
    # every predicted boundary right in a one-phase window: all-windows = cross-phase hits + one-phase hits
    rng = np.random.default_rng(0)
    z, z_hat = rng.integers(0, 2, (200, 4)), rng.integers(0, 2, (200, 4))
    valid = np.ones((200, 4), bool)
    m = ev.transition_metrics(z, z_hat, valid)
    single = ~ev.cross_phase(z, valid)
    quiet = single & (z_hat == z_hat[:, :1]).all(1)  # one-phase windows predicted without a boundary
    hits = m["transition_type_accuracy"] * m["transition_windows"] + quiet.sum()
    assert m["transition_windows_all"] == 200 and m["transition_windows"] == (~single).sum()
    assert m["transition_type_accuracy_all"] == pytest.approx(hits / 200)


def test_timing_coverage_is_the_share_of_cross_phase_windows_timed():
    z = np.array(
        [
            [W, W, A, A],  # 1: W->A predicted at h=2                 -> timed (error 1)
            [W, W, A, A],  # 2: predicted W->RELEASE                  -> not timed
            [A, A, R, R],  # 3: A->R exact                            -> timed (error 0)
            [A, R, R, R],  # 4: no boundary predicted                 -> not timed
            [W, W, W, W],  # 5: one phase, predicted so               -> neither counted nor timed
        ]
    )
    z_hat = np.array([[W, A, A, A], [W, W, R, R], [A, A, R, R], [A, A, A, A], [W, W, W, W]])
    m = ev.transition_metrics(z, z_hat, np.ones((5, 4), bool))
    assert m["timing_windows"] == 2 and m["transition_windows"] == 4
    assert m["timing_coverage"] == pytest.approx(2 / 4) and m["transition_timing_error"] == pytest.approx(0.5)
    assert np.isnan(ev.transition_metrics(z[4:], z_hat[4:], np.ones((1, 4), bool))["timing_coverage"])  # no W_cross


def test_invalid_positions_never_count():
    # window 2 has only 2 valid positions; its invalid positions carry a wrong phase
    z = np.array([[W, W, A, A], [A, R, R, R]])
    valid = np.array([[T, T, T, T], [T, T, F, F]])
    z_hat = np.array([[W, W, A, A], [A, R, H_, H_]])
    m = ev.phase_metrics(z, z_hat, valid, K=4)
    assert m["accuracy"] == 1.0  # counting invalid: 6/8
    np.testing.assert_allclose(m["accuracy_per_h"], [1, 1, 1, 1])  # counting invalid: h=3 -> 1/2
    assert m["macro_f1"] == 1.0  # counting invalid: F1_H = 0 enters
    assert m["transition_type_accuracy"] == 1.0  # counting invalid: A->R->H misses
    assert m["confusion"].sum() == 6
    # anything else at invalid positions (predictions *and* labels) changes no metric
    rng = np.random.default_rng(0)
    z2, zh2 = z.copy(), z_hat.copy()
    z2[~valid], zh2[~valid] = rng.integers(0, 4, (~valid).sum()), rng.integers(0, 4, (~valid).sum())
    m2 = ev.phase_metrics(z2, zh2, valid, K=4)
    assert all(same(m[k], m2[k]) for k in m)


def _actions():
    """Three windows, H=3, d_a=8; GT joints are 0 rad, predictions off by a constant per window."""
    z = np.array(
        [
            [W, W, W],  # 1: single phase in GT (but predicted cross, see below)
            [W, A, A],  # 2: cross-phase in GT, position 3 invalid
            [R, R, H_],
        ]
    )  # 3: second phase only at an invalid position -> not cross
    valid = np.array([[T, T, T], [T, T, F], [T, T, F]])
    a_gt, a_pred = np.zeros((3, 3, 8)), np.zeros((3, 3, 8))
    a_pred[0, :, :7] = 0.1
    a_pred[1, :, :7] = 0.3
    a_pred[1, 2, :7] = 5.0  # garbage at the invalid position
    a_pred[2, :, :7] = 0.2
    a_gt[:, :, 7] = [[0, 0, 1], [1, 1, 1], [0, 0, 0]]
    a_pred[:, :, 7] = [
        [0.4, 0.6, 0.5],  # ok; 0.6 > 0.5 vs open: wrong; 0.5 is not > 0.5 vs closed: wrong
        [0.51, 0.9, 0.0],  # ok; ok; invalid (would be wrong)
        [0.2, 0.7, 1.0],
    ]  # ok; wrong; invalid
    return a_pred, a_gt, z, valid


def test_joint_mae_in_radians_over_valid_positions():
    a_pred, a_gt, z, valid = _actions()
    m = ev.action_metrics(a_pred, a_gt, z, valid)
    # valid positions: 3 x 0.1 + 2 x 0.3 + 2 x 0.2 = 1.3 over 7 positions (each joint alike);
    # counting the invalid positions would give (1.3 + 5.0 + 0.2) / 9, the hand 0.2 more
    assert m["joint_mae"] == pytest.approx(1.3 / 7)
    # radians in, radians out: no rescaling (a 2x larger error gives a 2x larger MAE)
    assert ev.joint_mae(2 * a_pred, a_gt, valid) == pytest.approx(2 * 1.3 / 7)


def test_the_hand_dimension_is_a_parameter():
    a_pred, a_gt, z, valid = _actions()
    # the hand first: joints are dims 1..7 (dim 7 then holds the hand values, which differ)
    moved_pred, moved_gt = np.roll(a_pred, 1, -1), np.roll(a_gt, 1, -1)
    assert ev.joint_mae(moved_pred, moved_gt, valid, hand=0) == pytest.approx(1.3 / 7)
    assert ev.hand_accuracy(moved_pred, moved_gt, valid, hand=0) == pytest.approx(4 / 7)
    # no hand: all 8 dimensions are joints; hand accuracy is undefined
    hand_err = np.abs(a_pred[..., 7] - a_gt[..., 7])[valid].sum()
    assert ev.joint_mae(a_pred, a_gt, valid, hand=None) == pytest.approx((7 * 1.3 + hand_err) / (8 * 7))
    assert np.isnan(ev.action_metrics(a_pred, a_gt, z, valid, hand=None)["hand_accuracy"])


def test_cross_phase_is_decided_from_ground_truth():
    a_pred, a_gt, z, valid = _actions()
    assert ev.cross_phase(z, valid).tolist() == [F, T, F]
    m = ev.action_metrics(a_pred, a_gt, z, valid)
    assert m["cross_phase_windows"] == 1
    assert m["cross_phase_joint_mae"] == pytest.approx(0.3)  # window 2 only
    # window 3 changes phase only at an invalid position: counting it would give (0.3 * 2 + 0.2 * 2) / 4


def test_hand_accuracy_threshold_at_half():
    a_pred, a_gt, z, valid = _actions()
    # valid hits: window 1: 1 of 3; window 2: 2 of 2; window 3: 1 of 2 -> 4/7 (">= 0.5" would give 5/7)
    assert ev.action_metrics(a_pred, a_gt, z, valid)["hand_accuracy"] == pytest.approx(4 / 7)


def test_full_flag_keeps_only_full_windows():
    a_pred, a_gt, z, valid = _actions()
    full = valid.all(1)  # [T, F, F]
    m = ev.action_metrics(a_pred, a_gt, z, valid, full=full)
    assert m["windows"] == 1 and m["joint_mae"] == pytest.approx(0.1)
    assert m["cross_phase_windows"] == 0 and np.isnan(m["cross_phase_joint_mae"])
    p = ev.phase_metrics(z, z, valid, K=4, full=full)
    assert p["windows"] == 1 and p["transition_windows"] == 0 and p["accuracy"] == 1.0


def test_mean_and_spread_over_seeds():
    assert ev.mean_and_spread([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1.0))  # sample std, ddof = 1
    assert ev.mean_and_spread([0.5]) == (0.5, 0.0)
