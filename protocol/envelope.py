"""Requests, replies and the checks every handler makes on its arguments.

Request `{"id": int, "op": str, ...}`; reply `{"id", "ok": true, ...}` or
`{"id", "ok": false, "error": {"code", "message"}}`.
"""

from __future__ import annotations

from typing import Any, TypeVar

from protocol.errors import ErrorCode, ProtocolError, bad_argument

PROTOCOL_VERSION = 1
"""The version a `hello` must name; bumped on any incompatible change to PROTOCOL.md."""

T = TypeVar("T")
_MISSING = object()


def ok_reply(request_id: int | None, fields: dict[str, Any] | None = None) -> dict[str, Any]:
    """A success reply carrying the handler's fields; the envelope's `id` and `ok` win over any field of the
    same name, and a success carries no `error`."""
    reply: dict[str, Any] = {k: v for k, v in (fields or {}).items() if k != "error"}
    reply.update(id=request_id, ok=True)
    return reply


def error_reply(request_id: int | None, error: ProtocolError) -> dict[str, Any]:
    """A failure reply; `request_id` is None when the request could not be read far enough to know it."""
    return {"id": request_id, "ok": False, "error": error.to_wire()}


def parse_request(message: dict[str, Any]) -> tuple[int, str]:
    """Return `(id, op)` of a request, or raise `bad_message` naming what is wrong."""
    request_id = message.get("id")
    if not isinstance(request_id, int) or isinstance(request_id, bool):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, "a request needs an integer 'id'")
    op = message.get("op")
    if not isinstance(op, str):
        raise ProtocolError(ErrorCode.BAD_MESSAGE, "a request needs a string 'op'")
    return request_id, op


def field(request: dict[str, Any], name: str, kind: type[T] | tuple[type, ...], default: Any = _MISSING) -> T:
    """Fetch a request field and check its type; `bad_argument` if it is missing or of the wrong type.

    bool is not accepted where int is asked for, and int is accepted where float is.
    """
    if name not in request or request[name] is None:
        if default is _MISSING:
            raise bad_argument(f"missing field '{name}'")
        return default
    value = request[name]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        return float(value)  # type: ignore[return-value]
    if isinstance(value, bool) and bool not in kinds:
        raise bad_argument(f"field '{name}' must be {_names(kinds)}, got bool")
    if not isinstance(value, kinds):
        raise bad_argument(f"field '{name}' must be {_names(kinds)}, got {type(value).__name__}")
    return value


def _names(kinds: tuple[type, ...]) -> str:
    return " or ".join(k.__name__ for k in kinds)
