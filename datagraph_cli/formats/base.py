"""The pieces every format model is made of: strict finite numbers, vectors, and the base class.

Numbers are strict: ``"0.5"`` is not a number (a string where a number belongs is a corrupt file, not
something to coerce), booleans are neither numbers nor counts, and NaN or Infinity is never a value.
Lists are accepted where a tuple is declared (JSON has no tuples).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, Strict

Num = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite number (an int is taken as a float; a string, a boolean, NaN or Infinity is refused)."""
Count = Annotated[int, Strict(), Field(ge=0)]
"""A count: an integer of 0 or more (not a boolean, not a float)."""
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]
Vec2 = tuple[Num, Num]
Vec3 = tuple[Num, Num, Num]
Quat = tuple[Num, Num, Num, Num]


class Record(BaseModel):
    """A part of a file: its declared fields typed, anything a newer version adds kept as it is."""

    model_config = ConfigDict(extra="allow")

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this record: every declared field and every kept extra, in order."""
        return self.model_dump(mode="json")

    def undeclared(self, where: str = "") -> list[str]:
        """The dotted paths of fields no model declares (the extras kept), here and in every part."""
        out = [f"{where}{k}" for k in self.model_extra or {}]
        for name in type(self).model_fields:
            out += _undeclared(getattr(self, name), f"{where}{name}.")
        return out


def _undeclared(value: Any, where: str) -> list[str]:
    if isinstance(value, Record):
        return value.undeclared(where)
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in _undeclared(v, f"{where}{i}.")]
    return []
