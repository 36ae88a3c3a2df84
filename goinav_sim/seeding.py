"""Stable integer keys of string ids, for seeding numpy generators.

Python's ``hash`` of a str is salted per process, so a seed built from it would change between runs
and between worker processes. Every RNG keyed by a job or episode id (the random policy, the odometry
drift walks of paper A.5.4) takes its key from here instead.
"""

from __future__ import annotations

import hashlib


def name_key(name: str) -> int:
    """A 64-bit integer of a string id (the first 8 bytes of its sha256, little-endian)."""
    return int.from_bytes(hashlib.sha256(str(name).encode()).digest()[:8], "little")
