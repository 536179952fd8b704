"""The fixed list of error codes and the one exception type that carries them."""

from __future__ import annotations

from enum import StrEnum


class ErrorCode(StrEnum):
    """Every error a server of this project may return. The value is what travels on the wire."""

    BAD_MESSAGE = "bad_message"
    """The bytes were not one msgpack map with string keys, or the envelope lacked `id`/`op`."""
    MESSAGE_TOO_LARGE = "message_too_large"
    """The length prefix was over the receiver's limit; the connection is closed after this reply."""
    UNKNOWN_OP = "unknown_op"
    """The server has no handler for this `op`; the `hello` reply lists the ones it has."""
    BAD_ARGUMENT = "bad_argument"
    """A field was missing, of the wrong type or out of range (an image of the wrong shape, say)."""
    PROTOCOL_VERSION = "protocol_version"
    """The client's `hello` named a protocol version this server does not speak."""
    NOT_READY = "not_ready"
    """The op needs something first: `hello` before anything else, `reset` before `step`."""
    EPISODE_OVER = "episode_over"
    """`step` after the round ended (terminated or truncated); call `reset`."""
    NOT_FOUND = "not_found"
    """A named thing (task, network, model file) does not exist."""
    MODEL_ERROR = "model_error"
    """A model file could not be loaded or does not fit; the old model, if any, keeps serving."""
    OVERLOADED = "overloaded"
    """The server holds as many connections as it may; retry later or elsewhere."""
    NOT_ALLOWED = "not_allowed"
    """A control op (`load_model`) that this server has turned off, or that needs its control token."""
    SHUTTING_DOWN = "shutting_down"
    """The server is stopping and takes no new work."""
    INTERNAL = "internal"
    """The handler failed unexpectedly; the server goes on serving. The message says what happened."""


class ProtocolError(Exception):
    """An error that travels as `{"code", "message"}`: raised by handlers, raised again by clients.

    `code` is one of `ErrorCode`; `message` says what was wrong and, where it can, what to do.
    """

    def __init__(self, code: ErrorCode | str, message: str) -> None:
        self.code = ErrorCode(code) if code in ErrorCode._value2member_map_ else code
        self.message = message
        super().__init__(f"{self.code}: {message}")

    def to_wire(self) -> dict[str, str]:
        """The `error` field of a reply."""
        return {"code": str(self.code), "message": self.message}

    @classmethod
    def from_wire(cls, error: object) -> ProtocolError:
        """Rebuild the exception from a reply's `error` field, tolerating a malformed one."""
        if isinstance(error, dict):
            return cls(str(error.get("code", ErrorCode.INTERNAL)), str(error.get("message", "")))
        return cls(ErrorCode.BAD_MESSAGE, f"reply carried a malformed error field: {error!r}")


def bad_argument(message: str) -> ProtocolError:
    """Shorthand for the most common handler error."""
    return ProtocolError(ErrorCode.BAD_ARGUMENT, message)


class EpisodeOver(RuntimeError):
    """A round that is over (or was never started) was asked to step or for its teacher's action; reset.

    Raised alike by the in-process environment and by `RemoteEnv` (from the wire code `episode_over`).
    """
