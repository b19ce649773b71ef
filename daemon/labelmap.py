"""Source labels -> model marker order, computed once per label tuple, applied per frame as index arrays.

A source names its markers its own way and in its own order; the pipeline wants ``model.labels`` order.
:class:`LabelMap` keeps one preallocated ``(len(model.labels), 3)`` array. For each new label tuple (a
driver hands out the same tuple object frame after frame, so the check is an identity test) it builds the
index arrays once; per frame it is one fancy-index copy, plus two cheap checks that turn invalid and absurd
coordinates into NaN (the pipeline then fills or holds them). Model markers the source does not send stay
NaN and are reported once per label tuple. With ``source_units`` different from the model's, positions are
scaled on the way (one more numpy call).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from ..drivers.frame import MarkerFrame

log = logging.getLogger(__name__)

#: a coordinate farther than this from the origin (metres, converted to the model's units) is absurd
ABSURD_METRES = 1000.0
UNIT_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


class LabelMap:
    """Maps frames onto ``labels`` (the model's marker order).

    Not thread-safe: one instance per worker thread (it owns the output buffer).

    Attributes:
        missing: model labels absent from the current source label tuple.
        rejected: markers turned to NaN so far because a coordinate was absurd (beyond ``limit``) or inf.
        remaps: how many distinct label tuples were seen.
    """

    def __init__(self, labels: Sequence[str], units: str = "mm", source_units: str = "") -> None:
        self.labels = tuple(labels)
        self.limit = ABSURD_METRES * 1000.0 / UNIT_MM[units]
        #: source units -> model units factor (1.0: none)
        self.scale = UNIT_MM[source_units] / UNIT_MM[units] if source_units else 1.0
        self._out = np.full((len(self.labels), 3), np.nan)
        self._src_labels: tuple[str, ...] | None = None
        self._src = np.zeros(0, dtype=np.intp)
        self._dst = np.zeros(0, dtype=np.intp)
        self._tmp = np.zeros((0, 3))
        self.missing: tuple[str, ...] = self.labels
        self.rejected = 0
        self.remaps = 0

    def _rebuild(self, labels: tuple[str, ...]) -> None:
        where = {label: i for i, label in enumerate(labels)}
        pairs = [(where[label], j) for j, label in enumerate(self.labels) if label in where]
        self._src = np.array([p[0] for p in pairs], dtype=np.intp)
        self._dst = np.array([p[1] for p in pairs], dtype=np.intp)
        self.missing = tuple(label for label in self.labels if label not in where)
        self._out[:] = np.nan
        self._tmp = np.zeros((len(pairs), 3))
        self._src_labels = labels
        self.remaps += 1
        if self.missing:
            log.warning(
                "the source sends no marker(s) %s of the model's %d: they are filled in by the model",
                ", ".join(self.missing), len(self.labels),
            )
        else:
            log.info("source labels mapped onto the model (%d of %d source markers used)",
                     len(pairs), len(labels))

    def apply(self, frame: MarkerFrame) -> np.ndarray:
        """(len(labels), 3) positions of ``frame`` in model order, NaN where missing/invalid/absurd.

        The returned array is reused by the next call.
        """
        if frame.labels is not self._src_labels:
            if frame.labels != self._src_labels:
                self._rebuild(frame.labels)
            else:
                self._src_labels = frame.labels  # an equal tuple: compare by identity from now on
        out = self._out
        dst = self._dst
        src = self._src
        if self.scale != 1.0:
            np.multiply(frame.positions[src], self.scale, out=self._tmp)
            out[dst] = self._tmp
        else:
            out[dst] = frame.positions[src]
        valid = frame.valid[src]
        if not valid.all():
            out[dst[~valid]] = np.nan
        # NaN compares False, so this flags only inf and absurd coordinates
        bad = np.abs(out) > self.limit
        if bad.any():
            rows = bad.any(axis=1)
            self.rejected += int(rows.sum())
            out[rows] = np.nan
        return out
