"""The interface every output follows: :class:`Publisher` (re-exported by the package).

One instance per output, created, used and closed by one thread (the one that uses its socket); the
senders call it through an :class:`~.guard.OutputGuard`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import zmq

if TYPE_CHECKING:
    from .face import Face

__all__ = ["Publisher"]


class Publisher(Protocol):
    """What every output implements (one instance per output, used by one thread).

    ``frame`` and ``frames`` get the FAP values in the order of the ``numbers`` the output was opened with
    (or last given to ``set_numbers``), and the frame's :class:`~.face.Face` (ARKit blendshapes, head
    rotation, raw markers) when the config has a face output on (see :class:`~.face.FaceStage`). An output
    that stamps its own publish time (ZeroMQ: ``t_pub`` in the message) returns it; the others return None
    and the caller uses its own clock. Send errors it retries are counted in ``stats``, never raised; an
    error it cannot go on after (a full disk, a closed socket) raises, and the sender's
    :class:`~.guard.OutputGuard` disables this output.
    """

    @classmethod
    def open(cls, section: Any, numbers: Sequence[int], *, fps: float | None = None,
             context: zmq.Context | None = None, labels: Sequence[str] = ()) -> Publisher:
        """Open the output its config ``section`` describes; ``fps`` is the source's rate when known,
        ``labels`` the model's marker labels (for outputs that send raw markers).

        Raises:
            PublishError: a socket cannot be bound (one line saying which and why).
        """
        ...

    def set_numbers(self, numbers: Sequence[int]) -> None:
        """The model changed (reload): later frames carry these FAP numbers."""
        ...

    def frame(self, seq: int, t_source: float | None, t_recv: float, faps: np.ndarray, pcs: np.ndarray,
              head: str, filled: Sequence[str], residual_mm: float, face: Face | None = None,
              clamped: int = 0) -> float | None:
        """One frame. ``faps``: (n_fap,) int32; ``pcs``: (K,) float64; ``clamped``: unidirectional FAPs
        clamped at 0 in it (``FrameResult.clamped``)."""
        ...

    def frames(self, seqs: Sequence[int], t_sources: Sequence[float | None], t_recvs: Sequence[float],
               faps: np.ndarray, pcs: np.ndarray, heads: Sequence[str], filled: Sequence[Sequence[str]],
               residual_mm: Sequence[float], face: Face | None = None,
               clamped: Sequence[int] | None = None) -> list[float] | None:
        """B frames, each exactly as :meth:`frame` would send it. ``faps``: (B, n_fap); ``pcs``: (B, K);
        ``face`` with a leading B axis; ``clamped``: B counts (None: all 0)."""
        ...

    def status(self, status: Mapping[str, Any]) -> None:
        """The once-a-second status map (sent, or a cue to flush)."""
        ...

    def stats(self) -> dict[str, int]:
        """Counters for the status map's ``publish`` entry, keys prefixed with the output name."""
        ...

    def close(self) -> None:
        ...
