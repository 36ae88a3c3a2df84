"""goinav_sim.seeding: the RNG keys of job and episode ids must not change between processes, Python
versions or releases, or a published rollout could not be replayed."""

import subprocess
import sys

from goinav_sim.seeding import name_key


def test_name_key_golden():
    # sha256("L0090-aligned-canonical")[:8] read little-endian; frozen so old runs replay.
    assert name_key("L0090-aligned-canonical") == 14594406054482255199
    assert name_key("") == 1449310910991872227
    assert 0 <= name_key("x") < 2**64


def test_name_key_same_in_another_process():
    # Python's own hash(str) is salted per process; the key must not be.
    code = "from goinav_sim.seeding import name_key; print(name_key('L0001-x'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout) == name_key("L0001-x")
