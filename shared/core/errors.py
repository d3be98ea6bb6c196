"""The one error type for bad input: it names what is at fault."""
from __future__ import annotations


class InputError(ValueError):
    """Bad module, library, assembly or message data.

    ``where`` names the module, field or message at fault (e.g. ``"module '21' joints[0].limits"``),
    ``reason`` says what is wrong with it.
    """

    def __init__(self, where: str, reason: str):
        self.where = where
        self.reason = reason
        super().__init__(f"{where}: {reason}")
