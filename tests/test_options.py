"""FitOptions and OutputOptions (issue 28): one options object each, validated once, with their
defaults stated once; fit_trial, FitResult.save and the batch take them."""

from __future__ import annotations

import dataclasses
import warnings

import pytest
from conftest import ROOT

from mocap_fit.batch import batch_options
from mocap_fit.errors import InputError
from mocap_fit.options import FitOptions, OutputOptions

SAMPLES = ROOT / "sample_trials"


@pytest.mark.parametrize("values, option", [
    ({"method": "best"}, "--method"), ({"phases": "some"}, "--phases"),
    ({"metric": "euclid"}, "--metric"), ({"grf_filter": "butter"}, "--grf-filter"),
    ({"correct": "everything"}, "--correct"), ({"outliers": "hide"}, "--outliers"),
    ({"sex": "other"}, "--sex"), ({"mass": -3.0}, "--mass"), ({"height": "tall"}, "--height"),
    ({"gravity": 0.0}, "--gravity"), ({"smooth": "fast"}, "--smooth"),
    ({"method": "paper", "smooth": "auto"}, "--smooth")])
def test_bad_fit_options_are_one_line_input_errors(values, option):
    with pytest.raises(InputError) as err:
        FitOptions(**values)
    assert option in str(err.value) and "\n" not in str(err.value)


def test_output_options_are_checked():
    for values, option in (({"fmt": "xlsx"}, "--format"), ({"trc_up": "x"}, "--trc-up")):
        with pytest.raises(InputError, match=option):
            OutputOptions(**values)
    assert OutputOptions().save_arguments() == {"rrd": True, "plots": True, "fmt": "csv",
                                                "trc_up": "z", "force": False}


def test_defaults_and_updates():
    o = FitOptions()
    assert (o.method, o.phases, o.smooth, o.smoothing, o.outliers) == ("exact", "auto", None,
                                                                      "auto", "drop")
    assert FitOptions(method="paper").smoothing == "none"
    p = o.updated(method="paper")  # the unresolved smooth follows the method
    assert p.smoothing == "none" and o.method == "exact"
    assert FitOptions(flight=[(0.1, 0.4)]).flight == ((0.1, 0.4),)
    assert FitOptions(flight=[]).flight is None
    with pytest.raises(InputError, match="not a fit option: speed"):
        FitOptions.from_mapping({"speed": 2})
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.method = "paper"


def test_trial_checks():
    o = FitOptions(smooth=60.0, flight=[(0.5, 9.0)])
    with pytest.raises(InputError, match="Nyquist"):
        o.check_trial(100.0, 2.0, "t.c3d")
    with pytest.raises(InputError, match="--flight"):
        o.updated(smooth=None).check_trial(200.0, 2.0, "t.c3d")
    o.updated(smooth=None, flight=None).check_trial(100.0, 2.0, "t.c3d")


def test_batch_options_split_a_mapping():
    fit, out = batch_options({"method": "paper", "rrd": False, "fmt": "parquet"}, None)
    assert fit == FitOptions(method="paper")
    assert out == OutputOptions(rrd=False, fmt="parquet")
    fit2, out2 = batch_options(fit, OutputOptions(plots=False))
    assert fit2 is fit and out2 == OutputOptions(plots=False)


def test_fit_trial_takes_the_options_or_their_keywords(tmp_path):
    """The same fit from options=FitOptions(...) and from the keyword arguments, and save takes
    OutputOptions."""
    from mocap_fit.pipeline import fit_trial

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = fit_trial(SAMPLES / "planar3.c3d", model=SAMPLES / "planar3_model.json",
                      options=FitOptions(method="paper", outliers="none"))
        b = fit_trial(SAMPLES / "planar3.c3d", model=SAMPLES / "planar3_model.json",
                      method="paper", outliers="none")
        c = fit_trial(SAMPLES / "planar3.c3d", model=SAMPLES / "planar3_model.json",
                      options=FitOptions(method="paper"), outliers="none")
    assert a.method == b.method == c.method == "paper"
    assert (a.after.q == b.after.q).all() and (a.after.q == c.after.q).all()
    with pytest.raises(InputError, match="not a fit option"):
        fit_trial(SAMPLES / "planar3.c3d", model=SAMPLES / "planar3_model.json", speed=3)
    out = a.save(tmp_path / "o", OutputOptions(rrd=False, plots=False))
    assert (out / "summary.json").exists() and not list(out.glob("*.rrd"))
