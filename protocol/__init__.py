"""The one wire protocol shared by the simulator server, the prediction server and the agent client.

A message is a 4-byte unsigned big-endian length followed by that many bytes of one msgpack map with
string keys. See PROTOCOL.md for the contract; this package is its only implementation in the project.
"""

from protocol.client import AsyncClient, Client, parse_address
from protocol.codec import decode_image, encode_image, pack, unpack
from protocol.envelope import PROTOCOL_VERSION
from protocol.errors import ErrorCode, ProtocolError
from protocol.framing import DEFAULT_MAX_MESSAGE
from protocol.server import Server, Session

__all__ = [
    "DEFAULT_MAX_MESSAGE",
    "PROTOCOL_VERSION",
    "AsyncClient",
    "Client",
    "ErrorCode",
    "ProtocolError",
    "Server",
    "Session",
    "decode_image",
    "encode_image",
    "pack",
    "parse_address",
    "unpack",
]
