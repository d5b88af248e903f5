"""A store seen through one protocol: a consumer given a ``Narrowed(store, StoreReader)`` fails with an
AttributeError on any call the protocol does not name, so a test shows what the consumer really needs."""

from __future__ import annotations

from typing import Protocol


def members(protocol: type) -> set[str]:
    """The names a protocol declares (its methods and attributes, inherited ones too)."""
    names: set[str] = set()
    for cls in protocol.__mro__:
        if cls in (Protocol, object) or not getattr(cls, "_is_protocol", False):
            continue
        names |= {n for n in vars(cls) if not n.startswith("_") and callable(vars(cls)[n])}
        names |= {n for n in getattr(cls, "__annotations__", {}) if not n.startswith("_")}
    return names


class Narrowed:
    """Only ``protocol``'s members of ``store``, each handed on to it."""

    def __init__(self, store, protocol: type):
        for name in members(protocol):
            setattr(self, name, getattr(store, name))
