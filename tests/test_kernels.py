"""Issue 15: the compiled kernels (mocap_fit.fit.kernels) against the numpy reference.

The fitted states must agree to 1e-9 rad and 1e-12 m, on synthetic trials and on real ones. The
before state (the independent fit) is compared on the frames its markers determine; where a
segment's roll comes from the weak roll prior (weight 1e-6 of its markers', independent.py), its
Wahba problem has an eigenvalue gap of about 1e-6 of its scale, and any two eigen-solvers agree
only to about eps / gap there: that bound is what those frames are held to.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import C3D_DIR, ROOT, require_corpus

from mocap_fit import jit
from mocap_fit.fit import kernels
from mocap_fit.fit.determination import determination
from mocap_fit.fit.exact1 import exact_stage1
from mocap_fit.fit.independent import independent_fit, segment_points, segment_wahba
from mocap_fit.fit.kernels import linalg
from mocap_fit.fit.kinematics import com
from mocap_fit.fit.problem import build_problem
from mocap_fit.fit.reference import Reference
from mocap_fit.fit.stage2 import differentiate, exact_stage2, momentum_reference
from mocap_fit.fit.tree import tree_layout
from mocap_fit.geometry.quaternion import davenport_k, quat_to_matrix
from mocap_fit.pipeline import fit_trial
from mocap_fit.simulate.body14 import (
    make_body,
    markers_from_poses,
    random_motion,
    trial_from_markers,
)

pytestmark = pytest.mark.skipif(jit.backend("numba") != "numba", reason="numba not importable")
EPS = np.finfo(float).eps
BODY_M = 2.0  # no lever arm in a body is longer: a rotation δ moves a CM by at most 2 m × δ


def assert_positions(ra: np.ndarray, rb: np.ndarray, qa: np.ndarray, qb: np.ndarray) -> None:
    """CMs agree to 1e-12 m, or to what the frame's orientation difference (held to 1e-9 rad)
    moves them by: where a segment's orientation is only weakly determined (a forearm and a hand
    with one marker each), the two solvers' minima differ at that conditioning."""
    dq = np.nan_to_num(angle(qa, qb)).max(axis=1)  # (F,) worst segment of the frame
    dr = np.nan_to_num(np.abs(ra - rb)).max(axis=(1, 2))
    assert (dr <= 1e-12 + BODY_M * dq).all()
    assert np.mean(dr <= 1e-12) > 0.99


def angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between quaternions, accurate near zero (2 |a − ±b|), rad."""
    s = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    return 2.0 * np.linalg.norm(a - s * b, axis=-1)


@pytest.fixture(scope="module")
def synthetic():
    body = make_body()
    R, r = random_motion(body, 400, rate=100.0, seed=3)
    labels, x = markers_from_poses(body.model, R, r)
    rng = np.random.default_rng(3)
    x = x + rng.normal(scale=0.0015, size=x.shape)
    x[rng.random(x.shape[:2]) < 0.03] = np.nan  # occlusions
    trial = trial_from_markers({lab: x[:, i] for i, lab in enumerate(labels)}, 100.0,
                               body.subject)
    prob = build_problem(body.model, trial)
    valid = np.ones(trial.n_frames, dtype=bool)
    valid[:150] = False  # part with the CM reference (P = 0), part with the root free
    return prob, com(prob, r), valid, trial.rate


def test_stage1_kernel_equals_reference(synthetic):
    prob, ref, valid, _ = synthetic
    a = exact_stage1(prob, ref, valid, backend="numba")
    b = exact_stage1(prob, ref, valid, backend="numpy")
    assert a.iterations == b.iterations
    assert angle(a.q, b.q).max() < 1e-9
    assert_positions(a.r, b.r, a.q, b.q)
    assert (a.undetermined == b.undetermined).all()


def test_stage2_kernel_equals_reference(synthetic):
    prob, ref_com, valid, rate = synthetic
    s1 = exact_stage1(prob, ref_com, valid)
    w, v = differentiate(s1.q, s1.r, rate)
    R = quat_to_matrix(s1.q)
    ref = Reference(com=ref_com, vel=np.gradient(ref_com, 1 / rate, axis=0), valid=valid,
                    phases=[], source="flight")
    mref = momentum_reference(prob, ref, R, s1.r, w, v, rate)
    for metric in ("identity", "kinetic"):
        wa, va = exact_stage2(prob, R, s1.r, w, v, mref, metric, backend="numba")
        wb, vb = exact_stage2(prob, R, s1.r, w, v, mref, metric, backend="numpy")
        assert np.abs(wa - wb).max() < 1e-9 * max(1.0, np.abs(wb).max())
        assert np.abs(va - vb).max() < 1e-12 * max(1.0, np.abs(vb).max())


def test_independent_kernel_equals_reference(synthetic):
    prob = synthetic[0]
    body, meas, w = segment_points(prob)
    ka = segment_wahba(body, meas, w, backend="numba")
    kb = segment_wahba(body, meas, w, backend="numpy")
    for i in (0, 1, 2, 5):  # centroids, attitude profiles, Σ w |a − ā|²
        assert np.allclose(ka[i], kb[i], rtol=1e-12, atol=1e-15)
    assert (ka[3] == kb[3]).all() and (ka[4] == kb[4]).all()  # degenerate, valid counts
    a = independent_fit(prob, backend="numba")
    b = independent_fit(prob, backend="numpy")
    assert (a.determined == b.determined).all()
    assert (a.roll_from_reference == b.roll_from_reference).all()
    d = angle(np.nan_to_num(a.q), np.nan_to_num(b.q))
    own = a.determined & ~a.roll_from_reference
    assert d[own].max() < 1e-9
    assert np.abs(a.r - b.r)[own].max() < 1e-12


def test_determination_kernel_equals_reference(synthetic):
    prob = synthetic[0]
    s1 = exact_stage1(prob, None, None)
    R = quat_to_matrix(s1.q)
    a = determination(prob, R, s1.r, backend="numba")
    b = determination(prob, R, s1.r, backend="numpy")
    assert np.allclose(a, b, rtol=1e-9, atol=1e-14)
    assert ((a < 1e-12) == (b < 1e-12)).all()  # the same degenerate blocks (λ_min at rounding)


def test_q_method_kernel_against_eigh():
    rng = np.random.default_rng(0)
    bm = rng.normal(size=(500, 3, 3))
    qa, gap_a = kernels.q_method(bm)
    vals, vecs = np.linalg.eigh(davenport_k(bm))
    qb = vecs[..., 3] * np.sign(vecs[..., 3, 3])[:, None]
    assert angle(qa, qb).max() < 1e-12
    assert np.allclose(gap_a, vals[:, 3] - vals[:, 2], rtol=1e-10)


def test_block_ldl_no_fill_and_solves():
    """The tree pattern eliminated from the leaves has no fill, and the block LDLᵀ solve agrees
    with LAPACK on a random symmetric positive definite matrix with that pattern."""
    body = make_body()
    prob_parent = np.array([body.model.names.index(j.parent) for j in body.model.joints])
    prob_child = np.array([body.model.names.index(j.child) for j in body.model.joints])
    n_s = len(body.model.names)
    lay = tree_layout(prob_parent, prob_child, n_s, -np.ones(n_s, dtype=int))
    # ancestor pairs (both orders, and the diagonal) plus the translation's row and column
    anc = sum(len(lay["path_seg"][s][lay["path_seg"][s] >= 0]) for s in range(n_s))
    assert lay["fill"] == 2 * anc - n_s + 2 * n_s + 1
    nb = n_s + 1
    rng = np.random.default_rng(1)
    dense = np.zeros((3 * nb, 3 * nb))
    pat = np.zeros((nb, nb), dtype=bool)
    for p in range(nb):
        pat[p, p] = True
        for u in range(lay["col_ptr"][p], lay["col_ptr"][p + 1]):
            pat[lay["col_idx"][u], p] = pat[p, lay["col_idx"][u]] = True
    jac = rng.normal(size=(6 * nb, 3 * nb))
    full = jac.T @ jac + np.eye(3 * nb)
    mask = np.kron(pat, np.ones((3, 3), dtype=bool))
    dense = np.where(mask, full, 0.0) + 3 * nb * np.eye(3 * nb)  # diagonally dominant: SPD
    blocks = dense.reshape(nb, 3, nb, 3).transpose(0, 2, 1, 3).copy()
    lmat = np.zeros_like(blocks)
    dinv = np.zeros((nb, 3, 3))
    linalg.ldl(blocks, lay["col_ptr"], lay["col_idx"], lmat, dinv)
    b = rng.normal(size=(nb, 3))
    x = np.zeros((nb, 3))
    linalg.ldl_solve(lay["col_ptr"], lay["col_idx"], lmat, dinv, b.copy(), x)
    assert np.allclose(x.ravel(), np.linalg.solve(dense, b.ravel()), rtol=1e-12, atol=1e-14)


def _fit_both(monkeypatch, **kw):
    out = {}
    for be in ("numba", "numpy"):
        monkeypatch.setenv(jit.ENV, be)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out[be] = fit_trial(**kw)
    return out["numba"], out["numpy"]


def _assert_same(a, b):
    assert a.iterations == b.iterations
    A, B = a.after, b.after
    assert (np.isfinite(A.q) == np.isfinite(B.q)).all()
    assert np.nanmax(angle(A.q, B.q)) < 1e-9
    assert_positions(A.r, B.r, A.q, B.q)
    assert np.nanmax(np.abs(A.w - B.w)) < 1e-7  # differentiated: the orientations' 1e-9 × rate
    assert np.nanmax(np.abs(A.v - B.v)) < 1e-9
    # before: the independent fit; exact where its markers determine the segment, eps / gap
    # where the roll prior decides (see the module docstring)
    own = a.before_valid & ~a.roll_prior
    d = np.nan_to_num(angle(a.before.q, b.before.q))
    assert d[own].max() < 1e-9
    assert d.max() < 1e-8


@pytest.mark.parametrize("case", ["jump", "btk", "jump2"])
def test_whole_fit_same_with_either_backend(monkeypatch, case):
    if case == "jump":
        kw = dict(trial=ROOT / "sample_trials/jump.c3d", static=ROOT / "sample_trials/static.c3d",
                  sex="male")
    else:
        require_corpus()
        kw = (dict(trial=C3D_DIR / "btk/PiG_Motion-FlatFoot-Full.c3d",
                   static=C3D_DIR / "btk/PiG_Calibration-FlatFoot-Full.c3d", sex="male")
              if case == "btk" else
              dict(trial=C3D_DIR / "c3d-org/sample00/Sample_Jump2.c3d", config="helen_hayes"))
    a, b = _fit_both(monkeypatch, **kw)
    _assert_same(a, b)
    if case != "btk":
        assert a.ref_valid.any()  # the CM reference (P = 0) was exercised


def test_backend_choice(monkeypatch):
    monkeypatch.setenv(jit.ENV, "numpy")
    assert jit.backend() == "numpy"
    monkeypatch.setenv(jit.ENV, "bogus")
    with pytest.raises(ValueError, match="MOCAP_FIT_KERNELS"):
        jit.backend()
    monkeypatch.delenv(jit.ENV)
    assert jit.backend() == "numba"


def test_a_changed_kernel_module_clears_the_whole_cache(tmp_path):
    """numba keys a kernel's cache on its own file: the digest of every module of the package
    (jit.kernels_digest) clears the package's cache when any of them changed, and only then."""
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    for name in ("exact1._assemble-1.py311.nbi", "exact1._assemble-1.py311.1.nbc"):
        (cache / name).write_text("x")
    assert jit.clear_stale_cache("a", [cache])  # no digest recorded: cleared, recorded
    assert not list(cache.glob("*.nb*"))
    (cache / "smooth._roughness-9.py311.nbi").write_text("x")
    assert not jit.clear_stale_cache("a", [cache])  # the same sources: kept
    assert (cache / "smooth._roughness-9.py311.nbi").exists()
    assert jit.clear_stale_cache("b", [cache])  # linalg.py edited, say: cleared
    assert not list(cache.glob("*.nb*"))
    digest = jit.kernels_digest()
    assert digest is not None and len(digest) == 64
    assert jit.kernels_folder().name == "kernels"
