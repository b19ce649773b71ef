"""Which column of a Vicon frame each LabeledRecon goes to: the (SubjectID, MarkerID) -> column map.

Built once per SubjectInfo change by :class:`MarkerColumns` from the stream's subjects and the driver's
``subject=`` choice: it names the frame's columns (``labels``: the marker names of the chosen subject, or
of the only subject; ``"Subject:Marker"`` for every marker of several subjects) and looks record ids up,
through a dense table when ids are small (at most :data:`DENSE_CELLS` cells), else a sorted search. The
fast path asks :meth:`MarkerColumns.of_records` for the columns of a whole record sequence, remembered by
the bytes of its (SubjectID, MarkerID) pairs (one entry per occlusion pattern, :data:`COLUMN_CACHE` at most).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from ..logthrottle import escape
from .objects import SubjectInfo

log = logging.getLogger(__name__)

DENSE_CELLS = 1 << 20  # largest (subject id x marker id) lookup table kept dense
COLUMN_CACHE = 256  # distinct (subject, marker) record sequences remembered (occlusion patterns)

#: (columns, record rows, identity): records ``rows`` go to ``columns``; identity = record i is column i
Columns = tuple[np.ndarray, np.ndarray, bool]


class MarkerColumns:
    """The column map of one SubjectInfo set; see the module docstring. ``subjects``: every subject's name."""

    def __init__(self, infos: Sequence[SubjectInfo] = (), subject: str | None = None, name: str = "vicon") -> None:
        self.subjects = tuple(s.name for s in infos)
        if subject is not None:
            chosen = [s for s in infos if s.name == subject][:1]
            qualify = False
        else:
            chosen = list(infos)
            qualify = len(infos) > 1
        labels: list[str] = []
        sids: list[int] = []
        mids: list[int] = []
        seen: set[str] = set()
        duplicates: list[str] = []
        for s in chosen:
            for marker_id, marker in s.markers:
                label = f"{s.name}:{marker}" if qualify else marker
                if label in seen:
                    duplicates.append(f"{s.name}:{marker}")
                    continue
                seen.add(label)
                labels.append(label)
                sids.append(s.subject_id)
                mids.append(marker_id)
        if duplicates:  # one line per subject list, names escaped (they come from the network)
            log.warning("%s: %d duplicate marker(s) ignored: %s", name, len(duplicates), escape(", ".join(duplicates)))
        self.labels = tuple(labels)
        sid = np.array(sids, np.uint64)
        mid = np.array(mids, np.uint64)
        cols = np.arange(len(labels), dtype=np.intp)
        self._dense: np.ndarray | None = None  # [subject id, marker id] -> column, -1 for none
        if len(labels) and (int(sid.max()) + 1) * (int(mid.max()) + 1) <= DENSE_CELLS:
            dense = np.full((int(sid.max()) + 1, int(mid.max()) + 1), -1, np.intp)
            dense[sid[::-1].astype(np.intp), mid[::-1].astype(np.intp)] = cols[::-1]  # first wins
            self._dense = dense
        keys = (sid << np.uint64(32)) | mid
        order = np.argsort(keys, kind="stable")
        self._keys, self._cols = keys[order], cols[order]
        self._cache: dict[bytes, Columns] = {}

    def lookup(self, s: np.ndarray, m: np.ndarray) -> np.ndarray:
        """Column of each (subject, marker) id pair, -1 for a pair that has no label. Shapes (k,) -> (k,)."""
        if not len(self._keys):
            return np.full(len(s), -1, np.intp)
        if self._dense is not None:
            ns, nm = self._dense.shape
            inside = (s < ns) & (m < nm)
            col = np.full(len(s), -1, np.intp)
            col[inside] = self._dense[s[inside].astype(np.intp), m[inside].astype(np.intp)]
            return col
        keys = (s.astype(np.uint64) << np.uint64(32)) | m.astype(np.uint64)
        at = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        return np.where(self._keys[at] == keys, self._cols[at], -1)

    def of_records(self, key: bytes, ids: np.ndarray) -> Columns:
        """The columns of a record sequence: ``ids`` (k,) u64 = SubjectID | MarkerID << 32 (the wire's two u32
        read as one), ``key`` their bytes; remembered by ``key``."""
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        col = self.lookup(ids & np.uint64(0xFFFFFFFF), ids >> np.uint64(32))
        rows = np.flatnonzero(col >= 0)
        identity = len(ids) == len(self.labels) and bool((col == np.arange(len(col))).all())
        if len(self._cache) >= COLUMN_CACHE:
            self._cache.clear()
        hit = self._cache[key] = (col[rows], rows, identity)
        return hit
