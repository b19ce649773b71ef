"""The one error of the blendshape package (a bad tuning file, calibration or map), a ``ValueError`` as the
CLI expects; its own module because tuning, calibration and the map all raise it."""

from __future__ import annotations


class BlendshapeError(ValueError):
    """A tuning file or calibration that cannot be used."""
