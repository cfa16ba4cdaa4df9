"""Who may release a latched estop (defence in depth behind the secure profile's access control).

An estop ``true`` from anyone latches (stopping is always safe). A release is honoured only from an allowed
source, configured in ``[safety] estop_release_sources``:

* ``"same_source"`` (the default): only a source that holds it. Every source that sent ``true`` while it
  was latched holds it too, like estop buttons wired in series: it clears when each holder has sent its
  ``false`` (a release by one holder while another still holds it is recorded, the robot stays stopped);
* ``"gid:<32 hex digits>"``: an rmw_zenoh publisher GID (the 16-byte GID in the sample's attachment);
* ``"zid:<hex>"``: a Zenoh session id, from the sample's ``source_info`` (bridge key style; set by this
  project's publishers, not by zenoh-bridge-ros2dds, which sends none);
* ``"any"``: anyone (the behaviour before this check; for a bench only).

A listed id, or anyone under ``"any"``, clears the estop whoever holds it.

The transport gives each sample a source identity string of the same form (``gid:`` in rmw_zenoh style,
``zid:`` in bridge style where ``source_info`` is present, else ``None`` = unidentified). An unidentified
latch can be released by an unidentified sender under ``same_source``: without any identity there is
nothing to compare, and a robot that no one can release is its own hazard. An identified latch cannot.

These ids IDENTIFY, THEY DO NOT AUTHENTICATE: the attachment and ``source_info`` are written by the sender,
and a GID or Zenoh id is easily copied from any sample it sent. Against a deliberate attacker only mutual
TLS plus access control (deploy/zenoh-secure.json5, docs/security.md) decides who may put on ``estop``.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from hdlrm.runtime.contract.errors import ConfigError

SAME_SOURCE = "same_source"
ANY_SOURCE = "any"
_ID = re.compile(r"^(gid:[0-9a-f]{32}|zid:[0-9a-f]{1,32})$")


def check_release_sources(key: str, entries: Sequence[str]) -> None:
    """Raise :class:`ConfigError` (one line) unless every entry is one of the forms above."""
    if not entries:
        raise ConfigError(f"{key} is empty: nobody could release an estop (use [\"{SAME_SOURCE}\"])")
    for e in entries:
        if e not in (SAME_SOURCE, ANY_SOURCE) and not _ID.match(e):
            raise ConfigError(
                f"{key} entry {e!r} is not '{SAME_SOURCE}', '{ANY_SOURCE}', 'gid:<32 hex>' or 'zid:<hex>' (lower case)"
            )


def _name(source: str | None) -> str:
    return source or "an unidentified source"


class ReleaseVerdict(StrEnum):
    """What a valid ``false`` did: cleared the estop, released one of several holders, or was refused."""

    CLEARED = "cleared"
    STILL_HELD = "still_held"  # a holder released; others still hold it (not a refusal)
    REFUSED = "refused"  # the source may not release it (counted as a rejection)


@dataclass(frozen=True)
class ReleaseResult:
    """:meth:`EstopAuthority.release`'s answer: the verdict and, unless cleared, why (one line)."""

    verdict: ReleaseVerdict
    why: str | None = None

    @property
    def cleared(self) -> bool:
        return self.verdict is ReleaseVerdict.CLEARED

    @property
    def refused(self) -> bool:
        return self.verdict is ReleaseVerdict.REFUSED


class EstopAuthority:
    """Who holds the estop, and whether a release clears it. Call :meth:`hold` for every ``true`` and
    :meth:`release` for every valid ``false`` under the caller's estop lock (the loop's ``_estop_lock``),
    so that a ``true`` and a release arriving together on two links cannot lose the ``true``. Thread-safe."""

    def __init__(self, allowed: Sequence[str] = (SAME_SOURCE,)):
        check_release_sources("safety.estop_release_sources", allowed)
        self.any = ANY_SOURCE in allowed
        self.same_source = SAME_SOURCE in allowed
        self.listed = frozenset(e for e in allowed if _ID.match(e))
        self._lock = threading.Lock()
        self._holders: list[str | None] = []  # in the order they pressed

    @property
    def latched_by(self) -> str | None:
        """The source that latched the current estop (None: unidentified, or not latched)."""
        with self._lock:
            return self._holders[0] if self._holders else None

    @property
    def holders(self) -> list[str | None]:
        with self._lock:
            return list(self._holders)

    def hold(self, source: str | None) -> None:
        """An estop ``true`` from ``source`` (the first one latches; later ones add holders)."""
        with self._lock:
            if source not in self._holders:
                self._holders.append(source)

    def release(self, source: str | None) -> ReleaseResult:
        """A valid ``false`` from ``source``: cleared, still held by others (a partial release by one
        holder), or refused (to be counted)."""
        with self._lock:
            if self.any or (source is not None and source in self.listed):
                self._holders.clear()
                return ReleaseResult(ReleaseVerdict.CLEARED)
            if self.same_source and source in self._holders:
                self._holders.remove(source)
                if not self._holders:
                    return ReleaseResult(ReleaseVerdict.CLEARED)
                others = ", ".join(_name(h) for h in self._holders)
                return ReleaseResult(ReleaseVerdict.STILL_HELD, f"released by {_name(source)}; still held by {others}")
            holders = ", ".join(_name(h) for h in self._holders) or "nobody"
        return ReleaseResult(ReleaseVerdict.REFUSED,
                             f"release ignored: from {_name(source)}, held by {holders}, not allowed")

    def clear(self) -> None:
        """The estop was cleared another way (a programmatic release): forget the holders."""
        with self._lock:
            self._holders.clear()
