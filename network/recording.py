"""A network run as one MCAP recording (``canloop network FILE --record OUT.mcap``; issue 22, point 3).

- ``/can/frames``: every frame of the network's timing at its reception instant (global time), sent by the node
  of the task that queued it (``Background`` for background traffic). A loop's Measurement(k, y) and
  Control(k, u) are encoded by the codec (busconf/canloop.dbc's layout, AUTOSAR E2E profile 2, counter k mod 16)
  with the values that loop's run computed, under the loop's identifier. So the recording's frames decode
  with the network's DBC (``--dbc``, :mod:`canloop.network.dbc`), one message pair per loop. A background
  frame carries its ``data``, or zeros: the random payloads of exact stuffing are not kept.
- ``/loops/LOOP/sample`` and ``/loops/LOOP/actuation``: one set of channels per loop, the schemas of the
  single-loop recording (:func:`canloop.recording.mcapfile.loop_topics`). t_k is the sensor task's release in
  global time and the actuation instant is t_k + tau_k. ``read_recording(path, loop=LOOP)`` reads one loop's
  set as a recording's samples.
- Metadata: ``network`` (name, file, seed, bit rate, stuffing); per loop, ``loop.LOOP`` (the configuration
  its run used, :meth:`ExperimentConfig.to_json`); and ``network_frames`` (the loops, each loop's Measurement and
  Control identifiers under ``ids``, and the count of frames left out, ``unencodable``). ``canloop replay``,
  ``compare`` and ``diagnose`` read one loop with ``--network-loop LOOP``.

A Measurement or Control whose value the frame cannot carry (a loop that diverged past the DBC's range) is left
out and counted in the metadata's ``unencodable``.
"""

from __future__ import annotations

import math
from pathlib import Path

BACKGROUND_NODE = "Background"


def record_network(net, doc: dict, path: Path) -> Path:
    """Write the report ``doc`` of :func:`canloop.network.run.run_network` (with its traces and timing) to
    ``path``, through a temporary name (whole or absent)."""
    import can

    from canloop.busconf.codec import default_codec
    from canloop.busconf.messages import Control, Measurement
    from canloop.recording.mcapfile import Recorder

    timing = doc["_timing"]
    loops = {lp["name"]: lp for lp in doc["loops"]}
    placements = {p.name: p for p in net.loops}
    codec = default_codec()
    quantise_u = codec.quantiser("Control", "u")
    sender = {}
    for name, frame in net.frames.items():
        sender[name] = net.tasks[frame.sent_by].node if frame.sent_by is not None else BACKGROUND_NODE
    role = {}
    for p in net.loops:
        role[p.measurement] = (p.name, "Measurement")
        role[p.control] = (p.name, "Control")

    events = []
    for name, rec in timing.frames.items():
        for t_rx, k in zip(rec.received_s, rec.ks):
            events.append((t_rx, name, k))
    events.sort(key=lambda e: (e[0], net.frames[e[1]].can_id))

    metadata = {"runtime": "network virtual-time", "seed": doc["seed"],
                "network": {"name": net.name, "file": net.where, "seed": doc["seed"],
                            "bitrate_bps": net.bitrate_bps, "stuffing": net.stuffing}}
    for lp in doc["loops"]:
        metadata[f"loop.{lp['name']}"] = lp["_trace"].config.to_json()
    tmp = path.with_name(f".{path.name}.part")
    unencodable = 0
    try:
        with Recorder(tmp, metadata, default_channel="network") as rec:
            for t_rx, name, k in events:
                frame = net.frames[name]
                if name in role:
                    loop_name, kind = role[name]
                    trace = loops[loop_name]["_trace"]
                    try:
                        obj = (Measurement(k, float(trace.y[k])) if kind == "Measurement"
                               else Control(k, quantise_u(float(trace.u[k]))))
                        msg = codec.encode_payload(obj, counter=k % 16)
                    except ValueError:  # not finite, or beyond the frame's range
                        unencodable += 1
                        continue
                    data = bytes(msg.data)
                else:
                    data = frame.data if frame.data is not None else bytes(frame.dlc)
                rec.frame(can.Message(timestamp=t_rx, arbitration_id=frame.can_id, is_extended_id=False,
                                      dlc=frame.dlc, data=data), t_rx, node=sender[name])
            for lp in doc["loops"]:
                trace, lt = lp["_trace"], timing.loops[lp["name"]]
                for k in range(len(trace.t)):
                    t_k = float(lt.t_k[k])
                    act = float(trace.t_act[k] - trace.t[k])
                    rec.loop_sample(lp["name"], {"k": k, "t_sample_s": t_k, "r": _number(trace.r[k]), "y": _number(trace.y[k]),
                                "u": _number(trace.u[k]), "theta": [float(v) for v in trace.theta[k]],
                                "tau_injected_s": _number(trace.tau_injected[k]),
                                "t_actuation_s": _number(t_k + act)})
            ids = {p.name: {"Measurement": net.frames[p.measurement].can_id, "Control": net.frames[p.control].can_id}
                   for p in net.loops}
            rec.record_metadata("network_frames", {"unencodable": unencodable, "loops": sorted(placements),
                                                   "ids": ids})
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _number(value) -> float | None:
    v = float(value)
    return v if math.isfinite(v) else None

