"""The CM the fit holds beyond a referenced interval (mocap_fit.fit.blend.continue_c2,
cm_target), the free CM's smoother (mocap_fit.fit.smooth.smooth_free_cm) and the reference's
force bias (mocap_fit.fit.reference, "Force bias")."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import ROOT

from mocap_fit.fit.blend import FADE_CHOICES_S, cm_target, continue_c2

SAMPLES = ROOT / "sample_trials"
RATE = 100.0


def _correction(n=400):
    """A reference's offset from the free CM as the walks have it: mm, up to 0.05 m/s and
    0.45 m/s² (m)."""
    t = np.arange(n) / RATE
    return np.column_stack([0.003 + 0.005 * np.sin(9.4 * t), -0.003 + 0.004 * np.cos(7.0 * t),
                            0.002 * np.sin(5.0 * t)])


def test_continue_c2_keeps_value_rate_and_curvature_at_the_edges():
    """At each edge of an interval the continuation's velocity meets the correction's own (to
    10 % of its largest: 2.5 mm/s against 47, the edge quadratic's slope on a sine), and its
    acceleration steps by less than 0.3 m/s²: below the 0.44 m/s² of curvature a C¹ fade (none
    at the edge) steps by here, and far below the 4 m/s² of a 0.3 mm kink at the edge (a fade
    from a fitted line's intercept instead of the edge's own value). It ends with value, rate
    and curvature zero beyond its fade, and a gap between two intervals is held across."""
    n = 400
    corr = _correction(n)
    valid = np.zeros(n, dtype=bool)
    valid[100:160] = True
    valid[200:260] = True
    out, on = continue_c2(np.where(valid[:, None], corr, 0.0), valid, RATE)
    assert np.array_equal(out[valid], corr[valid])
    d1, d2 = np.diff(out, axis=0), np.diff(out, 2, axis=0)
    c1, c2 = np.diff(corr, axis=0), np.diff(corr, 2, axis=0)
    assert np.abs(c2).max() * RATE**2 == pytest.approx(0.44, abs=0.01)
    for e in (100, 160, 200, 260):  # the differences across the edge against the interior's
        assert np.abs(d1[e - 1] - c1[e - 1]).max() < 0.1 * np.abs(c1).max()
        for i in (e - 2, e - 1):
            assert np.abs(d2[i] - c2[i]).max() * RATE**2 < 0.3
    assert on[160:200].all()  # the gap is held across
    span = int(FADE_CHOICES_S[-1] * RATE)
    assert not on[: 100 - span - 1].any() and not on[260 + span + 1:].any()
    assert np.abs(out[~on]).max() == 0.0


def test_cm_target_is_the_reference_where_it_applies_and_the_free_cm_plus_its_offset_else():
    n = 300
    t = np.arange(n) / RATE
    free = np.column_stack([1.2 * t, 0.1 * np.sin(t), 1.0 + 0.02 * np.sin(6 * t)])
    valid = np.zeros(n, dtype=bool)
    valid[120:200] = True
    ref = free + _correction(n)[:n]
    target, on = cm_target(np.where(valid[:, None], ref, np.nan), valid, free, RATE)
    assert np.array_equal(target[valid], ref[valid])
    assert on[valid].all() and not on[:20].any() and not on[-20:].any()
    assert np.allclose(target[~on], free[~on], atol=0.0)
    # the body does not jump at the edges, nor does its velocity step
    step = np.abs(np.diff(target, axis=0)[118:122]).max()
    assert step < 2 * np.abs(np.diff(free, axis=0)).max()


def test_smooth_free_cm_does_not_pull_the_free_frames_towards_the_origin():
    """The banded solve's floor (1e-12 of its mean diagonal, which the held frames' weight
    makes 5e-4) damps the change of the CM, not the CM: a smooth free CM 1.4 m from the origin
    stays where it is to 1e-9 m (solved for the CM itself it moved by 0.5 mm)."""
    from mocap_fit.fit.smooth import smooth_free_cm

    n = 240
    t = np.arange(n) / 120.0
    c = np.column_stack([0.7 - 0.5 * t, 0.26 + 0.0 * t, 1.4 - 0.3 * t])
    r = c[:, None, :] + np.zeros((1, 3, 3))  # three segments, all at the CM
    held = np.zeros(n, dtype=bool)
    held[100:160] = True
    out = smooth_free_cm(r, np.ones(3), held, 120.0)
    assert np.abs(out - r).max() < 1e-9
    assert np.array_equal(out[held], r[held])


def _sample_jump(gain: float):
    from mocap_fit.io import load_trial
    from mocap_fit.pipeline import fit_trial

    trial = load_trial(SAMPLES / "jump.c3d")
    for p in trial.force_plates:
        p.force = p.force * gain
        p.force_pt = p.force_pt * gain
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_trial(trial, model=SAMPLES / "jump_model.json", correct="none")


def test_reference_allows_for_a_plate_gain_error_and_only_where_it_is_significant():
    """The sample jump's plates agree with its markers: no bias is allowed for (the reference
    stays the plates' own; its estimate is within its noise). With both plates' gain 3 % high
    the reference finds k_z = 1/1.03 − 1 = −2.9 % (within a sixth of it), the same for the two
    plates (a foot on each: loaded together, they share one k), warns, and its residual force
    inside the interval is that error, Σ k_p F_z,p."""
    clean = _sample_jump(1.0)
    (a, _, _), = clean.reference_intervals
    k, est, se = clean.force_bias[a]
    assert k.shape == (2, 3) and not k.any() and (np.abs(est) < 2 * se + 0.01).all()
    assert not [w for w in clean.warnings if "disagree" in w]
    high = _sample_jump(1.03)
    (a, b, _), = high.reference_intervals
    k = high.force_bias[a][0]
    assert k[:, 2] == pytest.approx([1 / 1.03 - 1] * 2, abs=0.03 / 6)
    assert k[0, 2] == k[1, 2]
    assert any("the plates' force and the markers' CM disagree" in w for w in high.warnings)
    beyond = high.kinetics().after.force - high.bias_force()
    half = 5
    assert np.nanmax(np.abs(beyond[a + half:b - half])) < 1e-6 * high.model.mass * 9.81
    fb = high.summary()["reference_intervals"][0]["force_bias"]
    assert [e["plate"] for e in fb] == [p.index for p in high.trial.force_plates]
    assert fb[0]["per_vertical_force"][2] == pytest.approx(k[0, 2])
    assert fb[0]["at_body_weight_n"][2] == pytest.approx(k[0, 2] * high.model.mass * high.gravity)
