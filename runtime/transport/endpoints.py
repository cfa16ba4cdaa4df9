"""Zenoh endpoint syntax, checked where the config is read (no zenoh import): ``proto/address[:port]``.

zenoh refuses a listen port above 65535 only when the session opens, and retries a connect endpoint such as
``tcp/127.0.0.1:99999`` forever without a word; both are typos that no retry cures, so the config loader
(exit 2 at start-up) and :func:`hdlrm.runtime.transport.zenoh_transport.make_zenoh_config` refuse them.
"""

from __future__ import annotations

#: protocols whose address ends in ``:port``
PORTED = ("tcp", "udp", "tls", "quic", "ws")


def endpoint_error(ep: object) -> str | None:
    """Why ``ep`` is no usable Zenoh endpoint, or None. Only the form and the port are checked; whether the
    host resolves is zenoh's business (its error names it)."""
    if not isinstance(ep, str) or "/" not in ep:
        return f"{ep!r} is not of the form proto/address:port"
    proto, _, address = ep.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]  # endpoint metadata / config suffixes
    if proto not in PORTED:
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not host:
        return f"{ep!r} has no host:port"
    if not port.isdigit() or int(port) > 65535:
        return f"{ep!r}: port {port!r} is not a number in [0, 65535]"
    return None
