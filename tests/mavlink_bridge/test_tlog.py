"""The tlog written in blocks: a process killed with SIGKILL loses at most one block (less than
TLOG_BLOCK_BYTES, records from within tlog_block_s before its last one), none with
tlog_block_s = 0, where a chunk's records are on file before it is sent; what is written reads
back whole."""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from mavlink_bridge import codec, dialect
from mavlink_bridge.link import TLOG_BLOCK_BYTES, Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport

ROOT = Path(__file__).resolve().parents[2]
STEPS = 3000
#: plant outputs of one state (docs/fmu_variables.md)
OUT = dict(x=1.0, y=2.0, z=-3.0, vx=0.1, vy=0.2, vz=0.3, phi=0.01, theta=0.02, psi=0.3,
           p=0.01, q=0.02, r=0.03, img_u=300.0, img_v=200.0, visible=1.0)
#: a child that logs STEPS state chunks (one every ~0.3 ms), says when it is done, then hangs
CHILD = f"""
import sys, time
from mavlink_bridge import codec
from mavlink_bridge.link import Link, LinkConfig
from mavlink_bridge.transport import MemoryTransport
a, _ = MemoryTransport.pair()
link = Link(a, LinkConfig(1, 1, tlog=sys.argv[1], tlog_block_s=float(sys.argv[2])))
out = {OUT!r}
for k in range({STEPS}):
    link.send_wire(*codec.state_fields(out, k * 0.002))
    time.sleep(0.0003)
print(time.time(), flush=True)
time.sleep(600)
"""


def _killed_run(tmp_path, block_s: float):
    tlog = tmp_path / "link.tlog"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))}
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(tlog), repr(block_s)], stdout=subprocess.PIPE,
                         text=True, env=env)
    try:
        done_at = float(p.stdout.readline())
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    assert p.returncode == -signal.SIGKILL
    return tlog, done_at


@pytest.mark.parametrize("block_s", [0.25, 0.0])
def test_sigkill_loses_at_most_one_block(tmp_path, block_s):
    tlog, done_at = _killed_run(tmp_path, block_s)
    msgs = dialect.read_tlog(tlog) if tlog.exists() else []
    assert "BAD_DATA" not in {m.get_type() for m in msgs}
    stamps = [m.time_usec for m in msgs if m.get_type() == "IMAGE_FEATURES"]
    assert stamps == [k * 2000 for k in range(len(stamps))]            # whole records, in order
    size = tlog.stat().st_size if tlog.exists() else 0
    lost = STEPS - len(stamps)
    per_step = 3 * 8 + 167                  # three records (8-byte stamp + frame, 167 bytes in all) per state
    assert size == len(stamps) * per_step
    if block_s == 0.0:
        assert lost == 0
    else:
        assert lost * per_step < TLOG_BLOCK_BYTES
        # the last record written is at most block_s older than the last one logged
        last_written = msgs[-1]._timestamp if msgs else 0.0
        assert done_at - last_written <= block_s + 0.05, (done_at, last_written)


class _WatchedTransport(MemoryTransport):
    """The real memory transport, noting what the tlog file holds at each chunk it is handed."""

    def __init__(self, tlog: Path, *queues):
        super().__init__(*queues)
        self.tlog, self.on_file_at_send = tlog, []

    def send(self, data: bytes) -> None:
        msgs = dialect.read_tlog(self.tlog) if self.tlog.exists() else []
        self.on_file_at_send.append([m.time_usec for m in msgs if m.get_type() == "IMAGE_FEATURES"])
        super().send(data)


def test_with_every_chunk_written_at_once_a_chunk_is_on_file_before_it_goes(tmp_path):
    """tlog_block_s = 0 (helivs hil): a process killed right after a send still has that chunk's
    records on file, because they are written first; every send path (send_wire, send_group)."""
    tlog = tmp_path / "link.tlog"
    tx = _WatchedTransport(tlog, queue.SimpleQueue(), queue.SimpleQueue())
    with Link(tx, LinkConfig(1, 1, tlog=str(tlog), tlog_block_s=0.0)) as link:
        for k in range(5):
            parts = codec.state_fields(OUT, k * 0.002)
            link.send_group(codec.STATE_GROUP, parts) if k % 2 else link.send_wire(*parts)
    assert tx.on_file_at_send == [[j * 2000 for j in range(k + 1)] for k in range(5)]
