"""Option values parsed where argparse reads them (``type=``), so a command's code only sees parsed values.

A value that does not parse is argparse's usage error: one line naming the option and what it accepts, exit
status 2, before the command loads anything.
"""

from __future__ import annotations

import argparse
import enum
from collections.abc import Callable
from typing import TypeVar

from ..config import choice

E = TypeVar("E", bound=enum.StrEnum)


def enum_type(kind: type[E]) -> Callable[[str], E]:
    """An argparse ``type=`` for the closed set ``kind``: the member spelt by the option's text.

    Give ``choices=list(kind)`` as well, so ``--help`` shows the spellings (members print as their values).
    """

    def parse(text: str) -> E:
        return choice(kind, text, "the value", argparse.ArgumentTypeError)

    parse.__name__ = kind.__name__
    return parse
