"""Per-shape tuning after calibration (gain, offset, curve) and the TOML file that holds it.

    w = clip(gain * w ** curve + offset, 0, 1)

The map applies it per frame (:meth:`.stage.BlendshapeMap.tune`); here it is parsed and checked.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import BlendshapeError
from .formulas import UNMEASURABLE
from .names import INDEX


@dataclass(frozen=True)
class Tuning:
    """Per-shape adjustment after calibration: ``w = clip(gain * w ** curve + offset, 0, 1)``."""

    gain: float = 1.0
    offset: float = 0.0
    curve: float = 1.0


def parse_tuning(data: Mapping[str, object], source: str = "<tuning>") -> dict[str, Tuning]:
    """``{shape: {gain, offset, curve}}`` (a parsed TOML table) -> tunings; unknown names/keys rejected.

    Raises:
        BlendshapeError: unknown shape or key, a value out of range (gain >= 0, -1 <= offset <= 1,
            curve > 0), or a tuned shape the markers cannot measure.
    """
    out: dict[str, Tuning] = {}
    for name, table in data.items():
        if name not in INDEX:
            raise BlendshapeError(f"{source}: unknown blendshape {name!r} (ARKit names, e.g. jawOpen)")
        if name in UNMEASURABLE:
            raise BlendshapeError(f"{source}: {name} cannot be tuned: {UNMEASURABLE[name]}")
        if not isinstance(table, dict):
            raise BlendshapeError(f"{source}: [{name}] must be a table of gain, offset, curve")
        unknown = sorted(set(table) - {"gain", "offset", "curve"})
        if unknown:
            raise BlendshapeError(f"{source}: [{name}] unknown key(s) {', '.join(unknown)} (gain, offset, curve)")
        vals: dict[str, float] = {}
        for key, value in table.items():
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise BlendshapeError(f"{source}: [{name}] {key} must be a number, got {value!r}")
            vals[key] = float(value)
        t = Tuning(**vals)
        if t.gain < 0 or not -1 <= t.offset <= 1 or t.curve <= 0:
            raise BlendshapeError(f"{source}: [{name}] needs gain >= 0, -1 <= offset <= 1, curve > 0")
        out[name] = t
    return out


def load_tuning(path: str | Path) -> dict[str, Tuning]:
    """Read a tuning file (``[jawOpen]`` ``gain = 1.2`` ...); see :func:`parse_tuning`."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no such blendshape tuning file: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BlendshapeError(f"{p}: not valid TOML ({exc})") from None
    return parse_tuning(data, str(p))
