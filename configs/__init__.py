"""The shipped marker-set configurations (TOML), installed as ``mocap_fit.configs``."""
