"""Geometry below both the body model and the fit: quaternions (scalar-last, Hamilton) and
rigid registration (Davenport's q-method)."""
