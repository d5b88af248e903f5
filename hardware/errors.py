"""Errors the hardware layer raises, so callers can tell bad input from a broken cell."""

from __future__ import annotations


class InvalidActionError(ValueError):
    """An action that must not reach a driver: NaN, off the table, wrong shape.

    A ``ValueError`` subclass so plain ``except ValueError`` still catches it.
    """


class InvalidCloudError(ValueError):
    """A point cloud or frame with NaN/inf values, a wrong shape, or no points."""
