"""mocap-fit: physically consistent multibody kinematics from motion-capture markers.

The pipeline: :mod:`mocap_fit.io` (trials) -> :mod:`mocap_fit.model` (de Leva body model,
calibration) -> :mod:`mocap_fit.fit` (independent fit, stage 1, stage 2) ->
:mod:`mocap_fit.report` (tables, plots, Rerun). :func:`fit_trial` runs it on one trial
(its options in one :class:`FitOptions`, the outputs' in one :class:`OutputOptions`);
:func:`load_result` reads a finished fit back.
"""

import logging as _logging

from mocap_fit.errors import InputError, MocapFitError

# Warnings about a trial or a fit (also kept in FitResult.warnings) go to the "mocap_fit" logger;
# a library stays silent unless its user configures logging. The CLI prints them on stderr.
_logging.getLogger("mocap_fit").addHandler(_logging.NullHandler())

__version__ = "0.1.0"
__all__ = ["fit_trial", "FitResult", "FitOptions", "OutputOptions", "load_result",
           "LoadedResult", "InputError", "MocapFitError", "__version__"]


def __getattr__(name):
    if name in ("fit_trial", "FitResult"):
        from mocap_fit import pipeline

        return getattr(pipeline, name)
    if name in ("FitOptions", "OutputOptions"):
        from mocap_fit import options

        return getattr(options, name)
    if name in ("load_result", "LoadedResult"):
        from mocap_fit.report import load

        return getattr(load, name)
    raise AttributeError(name)
