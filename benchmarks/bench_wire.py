"""The control loop's MAVLink work per step, hot, through the project's Link objects on a memory
transport (no syscalls): the compiled readers and writers (``mavlink_bridge.loopjit``, unsigned
links), the whole-datagram ``struct`` path (``wire.FrameGroup``: ``Link.send_group``,
``Link.expect_group``; ``fast`` below) and pymavlink's generic path on the same messages, in the
same run.

    python benchmarks/bench_wire.py [--n 20000] [--signed]

Per step and per side, what each end of a lockstep run does with the two datagrams:

- ``state_send``: the plant node packs and sends the state (ATTITUDE, LOCAL_POSITION_NED,
  IMAGE_FEATURES): fast ``codec.state_fields`` + ``Link.send_group``; generic the three pymavlink
  messages (``codec.state_messages``) through ``Link.send``.
- ``state_read``: the controller node reads and judges it: fast ``Link._ingest`` of a link that
  takes the group whole + ``codec.state_values_problem`` + ``codec.pack_state``; generic the
  same link without the group (pymavlink's parser, message objects) + ``codec.state_problem``
  per message + ``codec.measurement``.
- ``reply_send`` / ``reply_read``: the same for the controller's setpoint + diagnostics and the
  plant node's ``codec.reply_values`` / ``codec.decode_setpoint``.
- ``compiled`` (unsigned only): ``StateWriter.pack`` + ``Link.send_chunk``; a link reading
  through ``StateReader.read`` + copying z out; ``ReplyWriter.pack`` + ``Link.send_chunk``; a
  link reading through ``ReplyReader.read`` + the Setpoint.

Prints one JSON object: medians over ``--repeat`` blocks of ``--n`` calls, us per call, and
``ratio_<what>`` = generic / fast, ``ratio_compiled_<what>`` = fast / compiled. Cold-cache costs in the alternating loop are 2-4x these (README).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.types import Command  # noqa: E402
import fmu_plant  # noqa: E402
from mavlink_bridge import codec, loopjit  # noqa: E402
from mavlink_bridge.link import Link, LinkConfig  # noqa: E402
from mavlink_bridge.transport import MemoryTransport  # noqa: E402

VEHICLE, CONTROLLER = (1, 1), (1, 191)
OUTPUTS = dict(x=13.0, y=-55.0, z=-55.0, vx=0.5, vy=-0.25, vz=0.125, phi=0.01, theta=-0.02, psi=0.3,
               p=0.1, q=-0.2, r=0.05, img_u=300.0, img_v=200.0, visible=1.0)
KEY = bytes(range(5, 37))


def _link(ids, key, peer=None, group=None) -> tuple[Link, MemoryTransport]:
    a, b = MemoryTransport.pair()
    link = Link(a, LinkConfig(*ids, key))
    if peer is not None:
        link.expect_peer(peer)
    if group is not None:
        link.expect_group(group, peer)
    return link, b


def _time(fn, n: int, repeat: int) -> float:
    """Median over ``repeat`` blocks of ``n`` calls of ``fn(i)``, us per call."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)


def measure(n: int, repeat: int, signed: bool) -> dict:
    key = KEY if signed else None
    limits, state_limits = codec.SetpointLimits(), codec.StateLimits()
    cmd = Command(45.0, np.array((0.1, -0.2, 0.03)), np.zeros(3))
    z = np.empty(15)
    res = {}

    plant, plant_rx = _link(VEHICLE, key)
    ctrl, ctrl_rx = _link(CONTROLLER, key)

    def drop(rx):
        while not rx._rx.empty():
            rx._rx.get_nowait()

    # --- sending (the queue of the other end is emptied between blocks, outside the timing)
    res["state_send_fast"] = _time(lambda i: plant.send_group(codec.STATE_GROUP, codec.state_fields(OUTPUTS, i * 0.002)), n, repeat)
    drop(plant_rx)
    res["state_send_generic"] = _time(lambda i: plant.send(*codec.state_messages(OUTPUTS, i * 0.002)), n, repeat)
    drop(plant_rx)
    group = codec.REPLY_GROUPS["torque"]
    res["reply_send_fast"] = _time(lambda i: ctrl.send_group(group, (
        codec.setpoint_fields(cmd, 2000 * i, "torque", limits, VEHICLE),
        codec.diagnostics_fields((1.0, 2.0, 3.0, 4.0), 2000 * i))), n, repeat)
    drop(ctrl_rx)
    res["reply_send_generic"] = _time(lambda i: ctrl.send(
        codec.setpoint_message(cmd, 2000 * i, "torque", limits, VEHICLE),
        codec.mav.MAVLink_ibvs_diagnostics_message(2000 * i, 1.0, 2.0, [3.0, 4.0])), n, repeat)
    drop(ctrl_rx)

    # --- reading: fresh chunks (signed frames must be new to pass the replay check)
    total = n * repeat

    def read(make_link, judge, fresh):
        link, _ = make_link()
        it = iter(fresh)
        return _time(lambda i: judge(link._ingest(next(it))), n, repeat)

    def state_chunks():
        tx, rx = _link(VEHICLE, key)
        for i in range(total):
            tx.send_group(codec.STATE_GROUP, codec.state_fields(OUTPUTS, i * 0.002))
        return [rx._rx.get_nowait() for _ in range(total)]

    def reply_chunks():
        tx, rx = _link(CONTROLLER, key)
        for i in range(total):
            tx.send_group(group, (codec.setpoint_fields(cmd, 2000 * i, "torque", limits, VEHICLE),
                                  codec.diagnostics_fields((1.0, 2.0, 3.0, 4.0), 2000 * i)))
        return [rx._rx.get_nowait() for _ in range(total)]

    def judge_state_fast(items):
        v = items[0][0]
        if codec.state_values_problem(v, state_limits) is None:
            codec.pack_state(v, z)

    def judge_state_generic(items):
        if all(codec.state_problem(m, state_limits) is None for m in items):
            codec.measurement(*items)

    def judge_reply_fast(items):
        codec.reply_values("torque", items[0][0], limits, VEHICLE)

    def judge_reply_generic(items):
        codec.decode_setpoint(items[0], limits, VEHICLE)
        codec.diagnostics_problem(items[1])

    res["state_read_fast"] = read(lambda: _link(CONTROLLER, key, VEHICLE, codec.STATE_GROUP), judge_state_fast, state_chunks())
    res["state_read_generic"] = read(lambda: _link(CONTROLLER, key, VEHICLE), judge_state_generic, state_chunks())
    res["reply_read_fast"] = read(lambda: _link(VEHICLE, key, CONTROLLER, group), judge_reply_fast, reply_chunks())
    res["reply_read_generic"] = read(lambda: _link(VEHICLE, key, CONTROLLER), judge_reply_generic, reply_chunks())
    if not signed:
        names = fmu_plant.OUTPUT_NAMES
        y = np.array([OUTPUTS.get(n, 0.0) for n in names])
        sw, rw = loopjit.StateWriter(names), loopjit.ReplyWriter(VEHICLE)
        sr = loopjit.StateReader(state_limits, VEHICLE)
        for fast in (sw, rw, sr):
            fast.warm_up()
        res["state_send_compiled"] = _time(lambda i: plant.send_chunk(
            codec.STATE_GROUP, sw.pack(plant.mav, y, i * 0.002)), n, repeat)
        drop(plant_rx)
        res["reply_send_compiled"] = _time(lambda i: ctrl.send_chunk(
            group, rw.pack(ctrl.mav, 2000 * i, cmd.u, cmd.tau, cmd.rates_sp, (1.0, 2.0, 3.0, 4.0))), n, repeat)
        drop(ctrl_rx)

        def compiled_link():
            link, other = _link(CONTROLLER, key, VEHICLE)
            link.expect_group(codec.STATE_GROUP, VEHICLE, read=sr.read)
            return link, other

        def judge_state_compiled(items):
            assert items[0][0].__class__ is np.ndarray, "the compiled reader declined"
            z[:] = items[0][0][:15]

        res["state_read_compiled"] = read(compiled_link, judge_state_compiled, state_chunks())
        rr = loopjit.ReplyReader(limits, VEHICLE, CONTROLLER)
        rr.warm_up()

        def compiled_reply_link():
            link, other = _link(VEHICLE, key, CONTROLLER)
            link.expect_group(group, CONTROLLER, read=rr.read)
            return link, other

        def judge_reply_compiled(items):
            v = items[0][0]
            assert v.__class__ is np.ndarray, "the compiled reader declined"
            codec.Setpoint(int(v[0]), float(v[1]), v[2:5], None)

        res["reply_read_compiled"] = read(compiled_reply_link, judge_reply_compiled, reply_chunks())
    out = {k: round(v, 2) for k, v in res.items()}
    for what in ("state_send", "state_read", "reply_send", "reply_read"):
        out[f"ratio_{what}"] = round(res[f"{what}_generic"] / res[f"{what}_fast"], 2)
    fast = sum(res[f"{w}_fast"] for w in ("state_send", "state_read", "reply_send", "reply_read"))
    generic = sum(res[f"{w}_generic"] for w in ("state_send", "state_read", "reply_send", "reply_read"))
    out |= {"step_fast_us": round(fast, 2), "step_generic_us": round(generic, 2),
            "ratio_step": round(generic / fast, 2)}
    if not signed:
        for what in ("state_send", "state_read", "reply_send", "reply_read"):
            out[f"ratio_compiled_{what}"] = round(res[f"{what}_fast"] / res[f"{what}_compiled"], 2)
        compiled = sum(res[f"{w}_compiled"] for w in ("state_send", "state_read", "reply_send", "reply_read"))
        out |= {"step_compiled_us": round(compiled, 2), "ratio_compiled_step": round(fast / compiled, 2)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20000, help="calls per timed block (default 20000)")
    ap.add_argument("--repeat", type=int, default=5, help="timed blocks, the median is reported (default 5)")
    ap.add_argument("--signed", action="store_true", help="MAVLink 2 signing on both links")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    out = {"signed": args.signed, "n": args.n, "repeat": args.repeat, "load_avg_1min": load}
    out |= measure(args.n, args.repeat, args.signed)
    out["load_avg_1min_after"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
