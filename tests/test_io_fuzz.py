"""Property-based: mutated and truncated C3D bytes either load or raise our clear error."""

from __future__ import annotations

import numpy as np
from conftest import C3D_DIR
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mocap_fit.errors import InputError
from mocap_fit.io import load_trial
from mocap_fit.trial import Trial

SOURCES = [(C3D_DIR / name).read_bytes() for name in
           ("c3d-org/sample02/pc_int.c3d", "c3d-org/sample02/sgi_real.c3d",
            "c3d-org/sample10/TYPE-2.C3D")]


def _check(tmp_path, data: bytes) -> None:
    path = tmp_path / "fuzz.c3d"
    path.write_bytes(data)
    try:
        trial = load_trial(path)
    except InputError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
        return
    assert isinstance(trial, Trial)
    assert trial.markers.ndim == 3 and trial.markers.shape[2] == 3


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(src=st.integers(0, len(SOURCES) - 1),
       edits=st.lists(st.tuples(st.integers(0, 4095), st.integers(0, 255)), min_size=1,
                      max_size=12))
def test_mutated_bytes(tmp_path, src, edits):
    data = bytearray(SOURCES[src])
    for pos, val in edits:
        data[pos % len(data)] = val
    _check(tmp_path, bytes(data))


@settings(max_examples=80, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(src=st.integers(0, len(SOURCES) - 1), frac=st.floats(0.0, 0.999))
def test_truncated_bytes(tmp_path, src, frac):
    data = SOURCES[src]
    _check(tmp_path, data[: int(len(data) * frac)])


def test_truncated_data_section_is_an_error(tmp_path):
    data = SOURCES[0]
    path = tmp_path / "cut.c3d"
    path.write_bytes(data[: len(data) - 4096])
    try:
        load_trial(path)
    except InputError as exc:
        assert "truncated" in str(exc)
    else:
        raise AssertionError("a truncated file loaded")
    assert np.frombuffer(data[:2], np.uint8)[1] == 0x50
