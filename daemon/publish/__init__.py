"""The outputs: one module per output, one registry, one interface.

:data:`OUTPUTS` maps an output name (the ``[publish.NAME]`` config section, see
:data:`visemespace.daemon.config.PUBLISH_SECTIONS`) to the module and class that implements it, as
``drivers.SCHEMES`` does for sources. Every output class follows :class:`Publisher`. A new output (Live
Link, VMC, LSL ...) is one module here, one entry in :data:`OUTPUTS` and one config section. (The
protocol lives in :mod:`.protocol`, so the guard can name it without importing this package.)

Every sender calls its outputs through one :class:`~.guard.OutputGuard`, so an output that raises is
closed and disabled while the others go on: the daemon's worker thread opens the enabled outputs with
:func:`open_publishers` and hands them to a guard; :class:`Publishers` bundles the same (and the face
stage) behind one call per frame for the other senders (the speech animator, the CLI).

Thread safety: an output is created, used and closed by one thread (the one that uses its socket).
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zmq

from ..config import PUBLISH_SECTIONS, Config
from ..core.model import Model
from .face import Face, FaceStage
from .guard import Call, Disabled, OutputGuard
from .protocol import Publisher
from .zmq import PublishError

log = logging.getLogger(__name__)

__all__ = ["OUTPUTS", "Call", "Disabled", "Face", "FaceStage", "OutputGuard", "PublishError", "Publisher",
           "Publishers", "open_publishers", "publisher_class"]

#: output name -> (module name inside this package, class name); the order is the send order
OUTPUTS: dict[str, tuple[str, str]] = {
    "zmq": ("zmq", "ZmqPublisher"),
    "osc": ("osc", "OscPublisher"),
    "fap": ("fapfile", "FapFilePublisher"),
    "livelink": ("livelink", "LiveLinkPublisher"),
    "vmc": ("vmc", "VmcPublisher"),
    "lsl": ("lsl", "LslPublisher"),
}


def publisher_class(name: str) -> Any:
    """The class for output ``name``; ``ValueError`` for an unknown one."""
    try:
        module_name, class_name = OUTPUTS[name]
    except KeyError:
        raise ValueError(f"unknown output {name!r} (known: {', '.join(OUTPUTS)})") from None
    module = importlib.import_module(f"{__name__}.{module_name}")
    return getattr(module, class_name)


def open_publishers(config: Config, numbers: Sequence[int], *, fps: float | None = None,
                    context: zmq.Context | None = None, labels: Sequence[str] = ()) -> dict[str, Publisher]:
    """Open every output the config enables, by name in :data:`OUTPUTS` order; all or none (on an error
    the ones already open are closed).

    Raises:
        PublishError: a socket cannot be bound.
    """
    unregistered = set(PUBLISH_SECTIONS) - set(OUTPUTS)
    if unregistered:  # pragma: no cover - a config section without a publisher is a programming error
        raise RuntimeError(f"config sections without an output: {sorted(unregistered)}")
    sections = config.outputs()
    out: dict[str, Publisher] = {}
    try:
        for name in OUTPUTS:
            if name in sections:
                out[name] = publisher_class(name).open(sections[name], numbers, fps=fps, context=context,
                                                       labels=labels)
    except BaseException:
        close_all(out.values())
        raise
    return out


def close_all(publishers: Any) -> None:
    """Close each output; one failing to close does not keep the others open."""
    for p in publishers:
        try:
            p.close()
        except Exception:
            log.exception("closing %s failed", type(p).__name__)


class Publishers:
    """Every output the config enables, behind one call per frame (for senders other than the worker).

    The outputs are called through an :class:`~.guard.OutputGuard`: one that raises is closed and
    disabled, the others get every frame; :attr:`disabled` says which failed and why (the CLI commands
    report it at the end), and :attr:`alive` turns False when none is left.

    Args:
        config: the config (its ``[publish.*]`` sections).
        numbers: the FAP numbers the model computes (ascending).
        fps: the frame rate for the ``.fap`` header (None: the section's ``fps``, else 60).
        context: ZeroMQ context (needed when ZeroMQ is on).
        model: the model the frames come from: needed when a face output is on (Live Link, VMC, LSL, the
            ZeroMQ blendshapes map), which get the blendshapes of each frame's ``pcs`` (no head rotation:
            these senders animate a face, not a tracked head).

    Raises:
        PublishError: a socket cannot be bound (one line saying which and why).
        ValueError: a face output without ``model``.
    """

    def __init__(self, config: Config, numbers: Sequence[int], *, fps: float | None = None,
                 context: zmq.Context | None = None, model: Model | None = None) -> None:
        self.face: FaceStage | None = None
        if config.wants_blendshapes:
            if model is None:
                raise ValueError("the blendshape outputs (Live Link, VMC, LSL, ZeroMQ blendshapes) need the model")
            self.face = FaceStage(model, config)
        labels = model.labels if model is not None else ()
        opened = open_publishers(config, numbers, fps=fps, context=context, labels=labels)
        zmq_pub = opened.get("zmq")
        #: the bound ZeroMQ endpoint (None when ZeroMQ is off)
        self.endpoint: str | None = getattr(zmq_pub, "endpoint", None) if zmq_pub is not None else None
        self.guard = OutputGuard(opened)

    @property
    def outputs(self) -> dict[str, Publisher]:
        """The live outputs by name."""
        return self.guard.outputs

    @property
    def disabled(self) -> dict[str, Disabled]:
        """The outputs that raised and were disabled, by name."""
        return self.guard.disabled

    @property
    def alive(self) -> bool:
        """Whether any output is still live (False: every one was disabled, or they are closed)."""
        return len(self.guard) > 0

    def set_numbers(self, numbers: Sequence[int]) -> None:
        self.guard.set_numbers(numbers)

    def frame(self, seq: int, t_source: float | None, t_recv: float, faps: np.ndarray, pcs: np.ndarray,
              head: str, filled: Sequence[str], residual_mm: float, clamped: int = 0) -> float:
        """Send one frame to every live output; returns ``t_pub`` (the ZeroMQ send time, else now)."""
        face = self.face.frame(pcs, None, None) if self.face is not None else None
        t_pub = self.guard.frame(seq, t_source, t_recv, faps, pcs, head, filled, residual_mm, face, clamped)
        return time.time() if t_pub is None else t_pub

    def status(self, status: Mapping[str, Any]) -> None:
        self.guard.status(status)

    def stats(self) -> dict[str, int]:
        """Every output's counters (a disabled one's as they were when it failed)."""
        return self.guard.stats()

    def close(self) -> None:
        """Close the live outputs (idempotent); one that fails to close shows in :attr:`disabled`."""
        self.guard.close()
