"""Options that are their own spelling: the base of every enum a user picks by name.

``gp.Method`` (the posterior's modes, which fusion calls ``Mode``) and fusion's ``Noise`` and
``Compensation`` derive from :class:`Option`, so a member compares equal to its spelling, prints as it
and parses from it with a message that lists the spellings. It lives below both ``gp`` and
``fusion`` because ``gp`` imports nothing from the vision side.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["Option"]


class Option(str, Enum):
    """An option that is also its spelling: compares equal to it, prints as it, and parses from it."""

    def __str__(self) -> str:
        return self.value

    def __repr__(self) -> str:  # messages quote the spelling a user types: 'rotation'
        return repr(self.value)

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @classmethod
    def parse(cls, value: str | Option, what: str):
        """The member spelled ``value``; ValueError naming ``what`` and the spellings otherwise."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown {what} {value!r}; expected one of {', '.join(m.value for m in cls)}") from None
