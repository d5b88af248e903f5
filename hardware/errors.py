"""The project's errors: the root every error it raises on purpose derives from, and the hardware layer's own.

``DeformpamError`` is the root (this is the bottom layer, so every package can import it): the CLI turns
any ``DeformpamError`` into ``deformpam CMD: error: ...`` and exit code 2, and lets any other exception (a
bug) show its traceback. Each error also keeps the built-in base it had before the root existed
(``ValueError`` for bad input, ``RuntimeError`` for a device that misbehaves, ``ImportError`` for a missing
extra), so plain ``except ValueError`` callers still catch it.
"""

from __future__ import annotations


class DeformpamError(Exception):
    """The root of every error the project raises on purpose: the message says what is wrong, for a person.

    Never raised itself; catch it where any refusal of the project is to be reported rather than debugged.
    """


class UsageError(DeformpamError, ValueError):
    """A request refused as given: a command-line option out of range, options that do not go together,
    a selection that holds no data, a name nothing ships. The message names the option or field and the value."""


class ConfigError(DeformpamError, ValueError):
    """A setting that cannot be used: a value out of range, an unknown name (task, preset, method, rule, metric),
    a field a configuration does not have. Raised by the configuration dataclasses and the functions that take
    settings, in every layer; the message names the field and the value."""


class InvalidActionError(DeformpamError, ValueError):
    """An action that must not reach a driver: NaN, off the table, wrong shape.

    A ``ValueError`` subclass so plain ``except ValueError`` still catches it.
    """


class InvalidCloudError(DeformpamError, ValueError):
    """A point cloud or frame with NaN/inf values, a wrong shape, or no points."""


class CellConfigError(DeformpamError, ValueError):
    """A cell file that cannot describe a safe cell: missing key, wrong type, unknown name."""


class DeviceNotConnectedError(DeformpamError, RuntimeError):
    """A command was sent to a robot or camera that is not connected (or lost its link)."""


class CameraNotConnectedError(DeviceNotConnectedError):
    """A capture was asked of a camera that is not connected."""


class RobotNotConnectedError(DeviceNotConnectedError):
    """A motion was asked of a robot that is not connected."""


class CameraTimeoutError(DeformpamError, RuntimeError):
    """A connected camera delivered no complete frame (colour and depth) within its timeout: it is
    there but not streaming (a USB link too slow, another program holding it, a stalled sensor)."""


class MissingDriverError(DeformpamError, ImportError):
    """A real driver's optional extra (``flexivrdk``, ``pyrealsense2``) is not installed."""


class UnsafePlanError(DeformpamError, RuntimeError):
    """Something other than an approved plan from the safety checker was handed to a robot,
    or an approved plan was altered or does not start where the robot is."""


class InvalidJointStateError(DeformpamError, RuntimeError):
    """A robot reported a joint state that is not a configuration its arms can be in (wrong
    length, NaN or inf, beyond a joint limit): a sensor, calibration or driver fault. Nothing
    may be planned from it: stop the robot and have the reading looked at."""


class SegmentationError(DeformpamError, ValueError):
    """The segmenter could not return exactly one object cloud; never a silent wrong cloud."""


class EmptyFrameError(SegmentationError):
    """The frame holds no usable depth, or nothing is left once the workspace is cropped."""


class ObjectNotFoundError(SegmentationError):
    """Points remain above the table, but none look like the task's object."""


class ObjectOffTableError(SegmentationError):
    """Object-coloured points lie outside the workspace (off the table or beyond the box)."""


class AmbiguousObjectError(SegmentationError):
    """Two or more separate clusters each look like the object; the segmenter will not guess."""
