"""Reporting: result tables, plots and the Rerun recording of a fit."""
