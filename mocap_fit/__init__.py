"""mocap-fit: physically consistent multibody kinematics from motion-capture markers.

The pipeline: :mod:`mocap_fit.io` (trials) -> :mod:`mocap_fit.model` (de Leva body model,
calibration) -> :mod:`mocap_fit.fit` (independent fit, stage 1, stage 2) ->
:mod:`mocap_fit.report` (tables, plots, Rerun). :func:`fit_trial` runs it on one trial.
"""

from mocap_fit.errors import InputError, MocapFitError

__version__ = "0.1.0"
__all__ = ["fit_trial", "FitResult", "InputError", "MocapFitError", "__version__"]


def __getattr__(name):
    if name in ("fit_trial", "FitResult"):
        from mocap_fit import pipeline

        return getattr(pipeline, name)
    raise AttributeError(name)
