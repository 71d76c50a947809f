"""Zenoh sessions and keys of the contract: ``<prefix>/<robot>/<topic>``.

Embedded default: a peer on 127.0.0.1 with multicast scouting off, so nothing
but loopback is touched and no router is needed; endpoints and mode are
options, so the same service joins a plant's routers unchanged.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

import zenoh

from factors.errors import EyesyncError

DEFAULT_PREFIX = "eyesync"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
INPUT_TOPICS = ("setup", "joint_states", "camera/target", "camera/line")
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_id(kind: str, value: str) -> str:
    """A robot id or key prefix segment: letters, digits, ``_`` and ``-`` only (no ``*``, ``$``, ``/``, ``..``)."""
    if not isinstance(value, str) or not _ID.match(value):
        raise EyesyncError(f"{kind} {value!r} must be 1-64 letters, digits, '_' or '-' (no wildcards or '/')")
    return value


@dataclass
class ZenohOptions:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)

    def config(self) -> zenoh.Config:
        if self.mode not in ("peer", "client", "router"):
            raise EyesyncError(f"zenoh mode must be peer, client or router, got {self.mode!r}")
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        if self.listen:
            c.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect:
            c.insert_json5("connect/endpoints", json.dumps(self.connect))
        return c


def key(prefix: str, robot: str, topic: str) -> str:
    return f"{prefix}/{robot}/{topic}"
