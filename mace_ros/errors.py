"""Errors the engine raises; the ROS layer maps each to a MoveIt error code."""


class MaceError(Exception):
    """Base of every error the engine raises on purpose."""


class InvalidInputError(MaceError, ValueError):
    """A caller passed something malformed: wrong shape, NaN, negative size, unknown name."""


class UnknownObjectError(MaceError, KeyError):
    """An edit named an obstacle id the world does not hold."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else "unknown object"


class CheckpointMismatchError(MaceError):
    """A checkpoint was trained for another robot, tip link or joint limits."""


class UnknownFrameError(InvalidInputError):
    """A header named a frame the server cannot express in its base frame."""
