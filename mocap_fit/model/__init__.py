"""Body model: de Leva parameters, marker-set configurations, calibration, ``model.json``."""

from mocap_fit.model.body import BodyModel, Joint, Segment
from mocap_fit.model.calibrate import calibrate
from mocap_fit.model.config import Config, load_config

__all__ = ["BodyModel", "Joint", "Segment", "calibrate", "Config", "load_config"]
