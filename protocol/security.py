"""TLS and the access token: what lets a server be reached beyond one machine safely (PROTOCOL.md, "Security").

Configured once, by flags or by the environment, which every process the launcher starts inherits:

- TLS. A server: `serve --tls-cert FILE --tls-key FILE` (`$ACTIVENAV_TLS_CERT`, `$ACTIVENAV_TLS_KEY`). A client:
  `--tls-ca FILE` (`$ACTIVENAV_TLS_CA`) checks the server's certificate against that CA; `$ACTIVENAV_TLS=1`
  against the system's CAs. Neither: plaintext.
- The access token. A server: `serve --access-token TOKEN` (`$ACTIVENAV_ACCESS_TOKEN`): every connection's
  `hello` must carry it. A client sends `$ACTIVENAV_ACCESS_TOKEN` as `hello`'s `access_token`.

A token is compared in constant time; a missing or wrong one is `not_allowed`. The model-control token of the
predictor (`--control-token`) is another, for `load_model` alone.
"""

from __future__ import annotations

import hmac
import os
import ssl
from typing import Any

TLS_CERT_ENV, TLS_KEY_ENV = "ACTIVENAV_TLS_CERT", "ACTIVENAV_TLS_KEY"
TLS_CA_ENV, TLS_ENV = "ACTIVENAV_TLS_CA", "ACTIVENAV_TLS"
ACCESS_TOKEN_ENV = "ACTIVENAV_ACCESS_TOKEN"


def server_context(cert: str | None, key: str | None) -> ssl.SSLContext | None:
    """The TLS context of a server with certificate chain `cert` and private key `key` (PEM files), TLS 1.2
    at least; None for neither. One without the other, or files that do not load, is a `ValueError`."""
    if not cert and not key:
        return None
    if not cert or not key:
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        raise ValueError(f"cannot load the TLS certificate {cert} with key {key}: {exc}") from None
    return context


def client_context(ca: str | None = None) -> ssl.SSLContext | None:
    """A client's TLS context: against the CA file `ca` (default `$ACTIVENAV_TLS_CA`), or the system's CAs
    where `$ACTIVENAV_TLS` is 1; None (plaintext) where neither is set."""
    ca = ca or os.environ.get(TLS_CA_ENV) or None
    if ca is None and os.environ.get(TLS_ENV, "") not in ("1", "true", "yes"):
        return None
    try:
        context = ssl.create_default_context(cafile=ca)
    except (OSError, ssl.SSLError) as exc:
        raise ValueError(f"cannot load the TLS CA file {ca}: {exc}") from None
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


def access_token() -> str | None:
    """The access token a client sends: `$ACTIVENAV_ACCESS_TOKEN`, or None."""
    return os.environ.get(ACCESS_TOKEN_ENV) or None


def token_matches(expected: str, given: Any) -> bool:
    """Whether `given` is the token `expected`, compared in constant time."""
    return isinstance(given, str) and hmac.compare_digest(given.encode(), expected.encode())


def is_loopback(host: str) -> bool:
    """Whether `host` (an address a server bound) is a loopback address."""
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def speaks_tls(host: str, port: int, timeout: float = 2.0) -> bool:
    """Whether the server at host:port completes a TLS handshake: asked only to explain a plaintext hello
    that the server closed (nothing is sent over this connection, and its certificate is not trusted)."""
    import socket

    probe = ssl.create_default_context()
    probe.check_hostname, probe.verify_mode = False, ssl.CERT_NONE
    try:
        with socket.create_connection((host, port), timeout=timeout) as raw, probe.wrap_socket(raw):
            return True
    except (OSError, ssl.SSLError):
        return False


def add_server_flags(parser: Any) -> None:
    """`--tls-cert`, `--tls-key` and `--access-token` on a `serve` command (each defaulting to its environment
    variable); `server_options(args)` turns them into the `Server` arguments."""
    group = parser.add_argument_group("security (each also from its environment variable)")
    group.add_argument("--tls-cert", default=os.environ.get(TLS_CERT_ENV), metavar="FILE",
                       help=f"serve TLS with this PEM certificate chain (${TLS_CERT_ENV})")  # fmt: skip
    group.add_argument("--tls-key", default=os.environ.get(TLS_KEY_ENV), metavar="FILE",
                       help=f"the certificate's PEM private key (${TLS_KEY_ENV})")  # fmt: skip
    group.add_argument("--access-token", default=os.environ.get(ACCESS_TOKEN_ENV), metavar="TOKEN",
                       help=f"every connection's hello must carry TOKEN (${ACCESS_TOKEN_ENV})")  # fmt: skip


def server_options(args: Any) -> dict[str, Any]:
    """The `Server` keyword arguments of `add_server_flags`' options."""
    return {"tls": server_context(args.tls_cert, args.tls_key), "access_token": args.access_token or None}
