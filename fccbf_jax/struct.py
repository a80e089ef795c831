"""The base of the library's frozen dataclasses (gains, beliefs, models, configurations)."""

from __future__ import annotations

import dataclasses

__all__ = ["Struct"]


class Struct:
    """``replace(**changes)``: a copy with the named fields changed (``dataclasses.replace``)."""

    __slots__ = ()

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)
