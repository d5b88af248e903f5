"""Errors the hardware layer raises, so callers can tell bad input from a broken cell."""

from __future__ import annotations


class InvalidActionError(ValueError):
    """An action that must not reach a driver: NaN, off the table, wrong shape.

    A ``ValueError`` subclass so plain ``except ValueError`` still catches it.
    """


class InvalidCloudError(ValueError):
    """A point cloud or frame with NaN/inf values, a wrong shape, or no points."""


class CellConfigError(ValueError):
    """A cell file that cannot describe a safe cell: missing key, wrong type, unknown name."""


class DeviceNotConnectedError(RuntimeError):
    """A command was sent to a robot or camera that is not connected (or lost its link)."""


class CameraNotConnectedError(DeviceNotConnectedError):
    """A capture was asked of a camera that is not connected."""


class RobotNotConnectedError(DeviceNotConnectedError):
    """A motion was asked of a robot that is not connected."""


class CameraTimeoutError(RuntimeError):
    """A connected camera delivered no complete frame (colour and depth) within its timeout: it is
    there but not streaming (a USB link too slow, another program holding it, a stalled sensor)."""


class MissingDriverError(ImportError):
    """A real driver's optional extra (``flexivrdk``, ``pyrealsense2``) is not installed."""


class UnsafePlanError(RuntimeError):
    """Something other than an approved plan from the safety checker was handed to a robot,
    or an approved plan was altered or does not start where the robot is."""


class InvalidJointStateError(RuntimeError):
    """A robot reported a joint state that is not a configuration its arms can be in (wrong
    length, NaN or inf, beyond a joint limit): a sensor, calibration or driver fault. Nothing
    may be planned from it: stop the robot and have the reading looked at."""


class SegmentationError(ValueError):
    """The segmenter could not return exactly one object cloud; never a silent wrong cloud."""


class EmptyFrameError(SegmentationError):
    """The frame holds no usable depth, or nothing is left once the workspace is cropped."""


class ObjectNotFoundError(SegmentationError):
    """Points remain above the table, but none look like the task's object."""


class ObjectOffTableError(SegmentationError):
    """Object-coloured points lie outside the workspace (off the table or beyond the box)."""


class AmbiguousObjectError(SegmentationError):
    """Two or more separate clusters each look like the object; the segmenter will not guess."""
