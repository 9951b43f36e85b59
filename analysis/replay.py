"""``canloop replay FILE.mcap``: what a recording says about the experiment it recorded.

From a recording written by :class:`canloop.recording.mcapfile.Recorder` (complete, or cut short by a killed recorder):

- ``ise``: the paper's performance index (section 5: ISE between t = 13 s and 38 s), recomputed from the recorded
  r(k), y(k) by the experiment's sampled definition (:func:`canloop.config.experiment.ise_sampled`), with ``h`` and
  ``ise_window_s`` from the recording's ``config`` metadata (named as in
  :class:`canloop.config.experiment.ExperimentConfig`; the paper's values when absent, and ``h_source`` /
  ``ise_window_source`` say which), next to ``ise_recorded``, the running ISE the nodes recorded last.
- injected against actual sampling-to-actuation delay (tau_k of the sequence against t_act,k - t_k), as
  ``delay_injected_ms`` and ``delay_actual_ms`` {mean, std} (std: population, ddof = 0);
- timing fidelity: ``actuation_error_ms`` = |t_act,k - (t_k + tau_k)| (t_k + max(d, tau_k) under the buffered
  compensator) and ``sampling_jitter_ms`` =
  |t_k - k h - offset| (offset: the median of t_k - k h, so a constant start-up offset is not counted as
  jitter), each {median, p99, max} (p99 by linear interpolation between order statistics, numpy's default);
- frame counts: ``frames`` {total, lost, rejected, by_message}; ``lost`` counts the loop's missing frames:
  samples measured but never given a u (a lost measurement frame) and samples given a u but never actuated (a
  lost control frame), up to the last actuated sample (a run cut short is not a loss); ``rejected`` counts the
  nodes' ``rejected`` events; ``by_message`` names frames by the DBC of :mod:`canloop.busconf`; beyond the
  required keys, ``invalid`` {reason: n} counts recorded frames the codec refuses (E2E, freshness) as an
  observer of the bus would, and ``sequence_gaps`` {message: n} the indices of the loop's messages missing from
  the recording;
- ``faults`` {watchdog_trips, late_frames, rejected_frames, restarts} from the node events;
- ``heartbeats``: every node's heartbeats as the bus carried them (:func:`heartbeat_report`): how many, the
  largest gap, first and last state, the slots skipped (index jumps outside a restart), and each silence longer
  than the consumer's timeout (:func:`canloop.nodes.heartbeat.consumer_timeout_s` at the recording's speed) as
  ``lost`` {node, last_s, last_state, until_s} (``until_s`` null: silent to the end of the recording), read from
  the frames alone, as a listener on the bus would have;
- ``recovered``: what the reader got out of the file (:func:`canloop.recording.mcapfile.read_recording`).

``--candump OUT.log`` writes the frames as ``candump -L`` lines (readable by python-can's ``can.LogReader``,
``canplayer`` and ``python -m cantools decode busconf/canloop.dbc``), atomically, the channel named as
``canloop dump`` names it. ``--to-bus BUS`` sends them onto a bus at their recorded timing, as ``canplayer`` does;
``--to-bus`` alone sends them to the one live run's bus (:func:`canloop.realtime.launcher.bus_of_live_run`).
``--live [PORT]`` serves the recording over Foxglove's WebSocket protocol (:mod:`canloop.recording.live`). ``--plots DIR`` writes PNGs of y, r, u against time
and of injected against actual delay.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable

from canloop.errors import InputError

HELP = "what a recording says: ISE, injected vs actual delay, timing fidelity, frames; candump export, bus replay"

_IFACE_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.\-]{0,14}$")  # a Linux interface name canplayer accepts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording made by scripts/up.sh or canloop sim --record")
    parser.add_argument("--loop", metavar="FILE.toml", default=None,
                        help="check that the recording was made with this loop file (default: its own loop)")
    parser.add_argument("--network-loop", metavar="LOOP", default=None,
                        help="of a network recording (canloop network --record), this loop's samples and frames")
    parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR (created if missing)")
    parser.add_argument("--candump", metavar="OUT.log", help="export the frames as a candump -L log")
    parser.add_argument(
        "--candump-channel",
        metavar="IFACE",
        help="interface name written in the candump log (default: the name canloop dump gives the recorded bus: "
        "udpmc0 on udp_multicast, the interface on SocketCAN; else the recorded channel, or vcan0)",
    )
    parser.add_argument("--to-bus", metavar="BUS", nargs="?", const="",
                        help="replay the frames onto BUS at their recorded timing (BUS left out: the live run's "
                             "bus, as canloop bus lists them; asked when there are several)")
    parser.add_argument(
        "--speed", type=float, default=1.0, metavar="S",
        help="with --to-bus or --live: replay S times faster (default 1)"
    )
    parser.add_argument("--live", type=_port, nargs="?", const=8765, default=None, metavar="PORT",
                        help="serve the recording over Foxglove's WebSocket protocol on PORT (default 8765; 0: any "
                             "free port) once a client subscribes, at its recorded timing, then until Ctrl-C")
    parser.add_argument("--live-host", default=None, metavar="ADDR",
                        help="address the live view binds (default 127.0.0.1, this machine only)")


def _port(text: str) -> int:
    """A TCP port 0..65535 for ``--live`` (0: any free port)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a port is 0..65535 (0: any free port)")
    return value


# --- metrics -------------------------------------------------------------------------------------------------


def recomputed_ise(t_s: list[float], r: list[float], y: list[float], window_s: tuple[float, float],
                   h_s: float) -> float:
    """The ISE of the recorded samples by the experiment's own definition (:func:`canloop.config.experiment.ise_sampled`:
    h * sum of (r(k) - y(k))^2 over the sampling instants in the window), so replay and simulation agree by
    construction. A recording holds only sampled y: when the experiment was scored with the continuous ISE,
    ``ise_recorded`` carries the nodes' own running value next to this one.
    """
    import numpy as np

    from canloop.config.experiment import ise_sampled

    error = np.asarray(r, dtype=float) - np.asarray(y, dtype=float)
    return ise_sampled(np.asarray(t_s, dtype=float), error, h_s, window_s)


def _order_stats(values: list[float]) -> dict[str, float | None]:
    import numpy as np

    if not values:
        return {"median": None, "p99": None, "max": None}
    array = np.asarray(values, dtype=float)
    return {"median": float(np.median(array)), "p99": float(np.percentile(array, 99)), "max": float(array.max())}


def _mean_std(values: list[float]) -> dict[str, float | None]:
    import numpy as np

    if not values:
        return {"mean": None, "std": None}
    array = np.asarray(values, dtype=float)
    return {"mean": float(array.mean()), "std": float(array.std())}


def _config_value(metadata: dict[str, Any], key: str, default: Any) -> tuple[Any, str]:
    from canloop.config.experiment import config_field

    value = config_field(metadata.get("config"), key)
    if value is not None:
        return value, "recording"
    return default, "paper"


def _checked_timing(h_s: Any, window: Any, recording: Any) -> tuple[float, tuple[float, float]]:
    """h and the ISE window from a recording's metadata, as numbers, or one InputError naming the key."""
    import math

    from canloop.errors import InputError

    where = f"{recording.path}: metadata config"
    try:
        h = float(h_s)
    except (TypeError, ValueError):
        raise InputError(f"{where} h = {h_s!r} is not a number of seconds") from None
    if not (math.isfinite(h) and h > 0):
        raise InputError(f"{where} h = {h_s!r} must be a finite number of seconds > 0")
    try:
        start, end = (float(window[0]), float(window[1]))
        if len(window) != 2:
            raise ValueError
    except (TypeError, ValueError, IndexError, KeyError):
        raise InputError(f"{where} ise_window_s = {window!r} is not [start, end] in seconds") from None
    if not (math.isfinite(start) and math.isfinite(end) and start <= end):
        raise InputError(f"{where} ise_window_s = {window!r} must be finite with start <= end")
    return h, (start, end)


def network_frame_ids(metadata: dict[str, Any]) -> dict[int, tuple[str, str]]:
    """``{identifier: (the template's message its payload is, its name on the network)}`` for the loops' frames of
    a network recording (its ``network_frames`` metadata, :mod:`canloop.network.recording`): every loop's as
    ``Measurement_LOOP`` / ``Control_LOOP``, or, read as one loop (``network_loop``), that loop's only, as
    ``Measurement`` / ``Control``. Empty for a single loop's recording."""
    known = metadata.get("network_frames")
    ids = known.get("ids") if isinstance(known, dict) else None
    if not isinstance(ids, dict):
        return {}
    chosen = metadata.get("network_loop")
    return {int(ident): (role, role if chosen is not None else f"{role}_{loop}")
            for loop, pair in ids.items() if chosen is None or loop == chosen
            for role, ident in pair.items()}


def _frame_accounting(frames: list[dict[str, Any]], network: dict[int, tuple[str, str]] | None = None,
                      one_loop: bool = False) -> dict[str, Any]:
    """Frames by DBC message name, and what an observer of the recorded bus finds wrong with them: frames the
    codec refuses (E2E CRC, unknown id, ... and, through a :class:`SequenceGuard` per message in log order,
    duplicates and stale replays) counted by reason, and the gaps in each message's sequence index (frames the
    recording never saw: lost on the bus, or by the recorder itself). ``network`` (:func:`network_frame_ids`):
    the loops' frames of a network recording, decoded as the template's messages they carry under their
    network names; ``one_loop``: only those are counted (one loop of the network, its own frames)."""
    import base64

    import can

    from canloop.busconf.codec import FrameRejected, SequenceGuard, default_codec

    codec = default_codec()
    network = network or {}
    names = {}
    for name in codec.messages:
        spec = codec.spec(name)
        names[(spec.frame_id, spec.is_extended)] = name
    guards: dict[str, SequenceGuard] = {}
    by_message: dict[str, int] = {}
    invalid: dict[str, int] = {}
    for frame in frames:
        ident, extended = frame["id"], frame["is_extended"]
        template, name = network.get(ident, (None, None)) if not extended else (None, None)
        if one_loop and template is None:
            continue
        if template is not None:  # the payload is the template's message under the network's identifier
            ident = codec.spec(template).frame_id
        else:
            name = names.get((ident, extended)) or (f"0x{ident:08X}" if extended else f"0x{ident:03X}")
        by_message[name] = by_message.get(name, 0) + 1
        msg = can.Message(arbitration_id=ident, is_extended_id=extended, dlc=frame["dlc"],
                          data=base64.b64decode(frame["data"]), is_remote_frame=frame.get("is_rtr", False),
                          is_error_frame=frame.get("is_error", False))
        try:
            decoded = codec.decode(msg)
            if decoded.seq is not None:
                guard = guards.setdefault(name if template is not None else "", SequenceGuard())
                guard.check(decoded, modulus=codec.spec(decoded.name).seq_modulus or 1 << 16)
        except FrameRejected as rejected:
            invalid[rejected.reason] = invalid.get(rejected.reason, 0) + 1
    lost: dict[str, int] = {}
    for key, guard in guards.items():  # key: a loop frame's network name, "" for the rest (the codec's names)
        for message, count in guard.lost.items():
            lost[key or message] = lost.get(key or message, 0) + count
    return {
        "by_message": dict(sorted(by_message.items())),
        "invalid": dict(sorted(invalid.items())),
        # the loop's messages only: a heartbeat's index jumps by design when its node skipped a slot (counted by
        # heartbeat_report as ``skipped``), which is not a frame lost
        "sequence_gaps": {name: int(count) for name, count in sorted(lost.items())
                          if not name.endswith("Heartbeat")},
    }


def heartbeat_report(recording: Any) -> dict[str, Any]:
    """What the recorded heartbeat frames say (see the module docstring): a
    :class:`~canloop.nodes.heartbeat.HeartbeatConsumer` run over the frames in log order, in experiment time.

    Supervised are the nodes heard at least once (a recording of the in-process loop has no Monitor); the DBC's
    heartbeat nodes never heard are listed in ``never_heard`` when any heartbeat is recorded at all."""
    import base64

    import can

    from canloop.busconf.codec import FrameRejected, Heartbeat, default_codec
    from canloop.nodes.heartbeat import HeartbeatConsumer, consumer_timeout_s

    codec = default_codec()
    names = [name for name in codec.messages if name.endswith("Heartbeat")]
    by_id = {codec.spec(name).frame_id: name for name in names}
    t0_ns = recording.t0_ns
    beats: list[tuple[float, Heartbeat]] = []
    for frame in recording.frames:
        if frame["id"] not in by_id or frame["is_extended"]:
            continue
        msg = can.Message(arbitration_id=frame["id"], is_extended_id=False, dlc=frame["dlc"],
                          data=base64.b64decode(frame["data"]))
        try:
            heartbeat = codec.to_payload(codec.decode(msg))
        except FrameRejected:
            continue  # counted as invalid by the frame accounting
        beats.append(((frame["log_time_ns"] - t0_ns) / 1e9, heartbeat))
    period = codec.spec(names[0]).cycle_time_s if names else None
    report: dict[str, Any] = {"period_s": period, "timeout_s": None, "nodes": {}, "lost": [], "never_heard": []}
    if not beats or not period:
        return report
    heard = sorted({hb.node for _, hb in beats}, key=[name[: -len("Heartbeat")] for name in names].index)
    try:
        speed = float(recording.metadata.get("speed") or 1.0)
    except (TypeError, ValueError):
        speed = 1.0  # a damaged speed in the metadata: supervise as at real time
    speed = speed if math.isfinite(speed) and speed > 0 else 1.0
    consumer = HeartbeatConsumer(tuple(heard), period, start_s=0.0, timeout_s=consumer_timeout_s(period, speed))
    report["timeout_s"] = consumer.timeout_s
    report["never_heard"] = [name[: -len("Heartbeat")] for name in names if name[: -len("Heartbeat")] not in heard]
    per_node: dict[str, dict[str, Any]] = {node: {"count": 0, "first_state": None, "last_state": None,
                                                 "last_s": None, "max_gap_s": None, "skipped": 0} for node in heard}
    last_index: dict[str, int] = {}
    open_losses: dict[str, dict[str, Any]] = {}

    def note(changes: list[Any]) -> None:
        for change in changes:
            if change.kind == "lost":
                loss = {"node": change.node, "last_s": change.last_s, "last_state": change.last_state, "until_s": None}
                open_losses[change.node] = loss
                report["lost"].append(loss)
            elif change.node in open_losses:
                open_losses.pop(change.node)["until_s"] = change.t_s

    for t_s, hb in beats:
        note(consumer.check(t_s))
        info = per_node[hb.node]
        if info["last_s"] is not None:
            gap = t_s - info["last_s"]
            info["max_gap_s"] = gap if info["max_gap_s"] is None else max(info["max_gap_s"], gap)
        if hb.node in last_index and hb.count > last_index[hb.node] + 1 and hb.state != "BootUp":
            info["skipped"] += hb.count - last_index[hb.node] - 1  # slots the node was too busy to serve
        last_index[hb.node] = hb.count
        info["count"] += 1
        info["first_state"] = info["first_state"] or hb.state
        info["last_state"] = hb.state
        info["last_s"] = t_s
        change = consumer.heard(hb, t_s)
        note([change] if change is not None else [])
    ends = [(frame["log_time_ns"] - t0_ns) / 1e9 for frame in recording.frames[-1:]]
    ends += [(event["log_time_ns"] - t0_ns) / 1e9 for event in recording.events[-1:]]
    note(consumer.check(max(ends)))
    report["nodes"] = per_node
    return report


def _buffer_s(metadata: dict) -> float | None:
    """d of a recording made under the buffered compensator (its configuration's), else None."""
    config = metadata.get("config")
    from canloop.config.compensators import REGISTRY
    from canloop.config.experiment import ExperimentConfig, config_field
    from canloop.config.setup import LoopSetup

    name = config_field(config, "compensator")
    if not isinstance(config, dict) or name not in REGISTRY or not REGISTRY[name].holds:
        return None

    return LoopSetup(ExperimentConfig.from_json(config, "recording metadata config")).buffer_s


def summarize(recording: Any) -> dict[str, Any]:
    """The replay report of a :class:`canloop.recording.mcapfile.Recording` (the ``--json`` document). Of one loop
    of a network recording (read with ``loop=``), the frames are that loop's."""
    from canloop import paper
    from canloop.recording.mcapfile import network_loops

    metadata = recording.metadata
    h_s, h_source = _config_value(metadata, "h", None)
    if h_source != "recording":
        h_s, h_source = _config_value(metadata, "h_s", paper.H_S)
    window, window_source = _config_value(metadata, "ise_window_s", paper.ISE_WINDOW_S)
    h_s, window = _checked_timing(h_s, window, recording)
    samples = recording.samples

    scored = [s for s in samples if s["t_sample_s"] is not None and s["r"] is not None and s["y"] is not None]
    ise = (recomputed_ise([s["t_sample_s"] for s in scored], [s["r"] for s in scored], [s["y"] for s in scored],
                          window, h_s) if scored else None)
    running = [s["ise"] for s in samples if s["ise"] is not None]
    from canloop.config.experiment import ise_coverage

    coverage = ise_coverage([s["k"] for s in scored], h_s, window)
    if coverage["covered_s"] is None:
        ise = None  # nothing of the window: no ISE at all

    actuation_error_ms = [abs(s["actuation_error_s"]) * 1e3 for s in samples if s["actuation_error_s"] is not None]
    hold_s = _buffer_s(metadata)
    if hold_s is not None:  # the buffered compensator: u(k) was due at t_k + max(d, tau_k), not t_k + tau_k
        actuation_error_ms = [abs(s["t_actuation_s"] - s["t_sample_s"] - max(hold_s, s["tau_injected_s"])) * 1e3
                              for s in samples if s["actuation_error_s"] is not None]
    timed = [s for s in samples if s["t_sample_s"] is not None]
    jitter_ms: list[float] = []
    if timed:
        import numpy as np

        deviation = np.array([s["t_sample_s"] - s["k"] * h_s for s in timed])
        jitter_ms = list(np.abs(deviation - np.median(deviation)) * 1e3)
    tau_ms = [s["tau_injected_s"] * 1e3 for s in samples if s["tau_injected_s"] is not None]
    actual_ms = [s["actuation_delay_s"] * 1e3 for s in samples if s["actuation_delay_s"] is not None]

    actuated = [s["k"] for s in samples if s["t_actuation_s"] is not None]
    last_actuated = max(actuated) if actuated else None
    lost_measurements = lost_controls = 0
    if last_actuated is not None:
        for s in samples:
            if s["k"] > last_actuated:
                continue
            if s["y"] is not None and s["u"] is None and s["t_actuation_s"] is None:
                lost_measurements += 1
            elif s["u"] is not None and s["t_actuation_s"] is None:
                lost_controls += 1

    network_loop = metadata.get("network_loop")
    accounting = _frame_accounting(recording.frames, network_frame_ids(metadata), one_loop=network_loop is not None)

    counts: dict[str, int] = {}
    events_by_node: dict[str, dict[str, int]] = {}
    overrun_ks: set[int] = {s["k"] for s in samples if s["overrun"]}
    overruns_without_k = 0
    for event in recording.events:
        kind = event["kind"]
        counts[kind] = counts.get(kind, 0) + 1
        per_node = events_by_node.setdefault(event["node"], {})
        per_node[kind] = per_node.get(kind, 0) + 1
        if kind == "overrun":
            if event.get("k") is None:
                overruns_without_k += 1
            else:
                overrun_ks.add(int(event["k"]))

    return {
        "file": str(recording.path),
        "network_loop": network_loop,
        "network_loops": network_loops(metadata),
        "ise": ise,
        "ise_complete": coverage["complete"],
        "ise_coverage": coverage,
        "ise_recorded": running[-1] if running else None,
        "ise_window_s": list(window),
        "ise_window_source": window_source,
        "h_s": h_s,
        "h_source": h_source,
        "samples": len(samples),
        "frames": {
            "total": sum(accounting["by_message"].values()),
            "lost": lost_measurements + lost_controls,
            "lost_measurement": lost_measurements,
            "lost_control": lost_controls,
            "rejected": counts.get("rejected", 0),
            **accounting,
        },
        "actuation_error_ms": _order_stats(actuation_error_ms),
        "sampling_jitter_ms": _order_stats(jitter_ms),
        "delay_injected_ms": _mean_std(tau_ms),
        "delay_actual_ms": _mean_std(actual_ms),
        "overruns": len(overrun_ks) + overruns_without_k,
        "faults": {
            "watchdog_trips": counts.get("watchdog_trip", 0),
            "late_frames": counts.get("late_frame", 0),
            "rejected_frames": counts.get("rejected", 0),
            "restarts": counts.get("restart", 0),
        },
        "heartbeats": heartbeat_report(recording),
        "events": events_by_node,
        "metadata": {key: metadata[key] for key in ("run", "seed", "config", "bus", "nodes") if key in metadata},
        "recovered": recording.recovered,
        "emulated_cpu": bool(metadata.get("emulated_cpu")),
    }


# --- outputs -------------------------------------------------------------------------------------------------


def _write_atomically(path: Path, write: Callable[[Any], None], mode: str = "w") -> None:
    """Write to a temporary file beside ``path`` and rename it into place: a failure leaves nothing behind; the
    file gets the ordinary mode, 0666 minus the umask (:func:`canloop.files.write_atomically`)."""
    from canloop.files import write_atomically

    write_atomically(path, write, mode)


def candump_lines(frames: list[dict[str, Any]], channel: str | None = None) -> list[str]:
    """``candump -L`` lines, ``(SECONDS.MICROS) IFACE ID#DATA``, one per recorded frame. Timestamps are the
    recorded instants (log time), truncated to microseconds as candump prints them."""
    import base64

    lines = []
    for frame in frames:
        iface = channel
        if iface is None:
            recorded = frame.get("channel") or ""
            iface = recorded if _IFACE_NAME.match(recorded) else "vcan0"
        sec, nsec = divmod(int(frame["log_time_ns"]), 1_000_000_000)
        data = base64.b64decode(frame["data"]).hex().upper()
        if frame.get("is_error"):
            text = f"20000080#{data}"
        else:
            ident = f"{frame['id']:08X}" if frame["is_extended"] else f"{frame['id']:03X}"
            if frame.get("is_rtr"):
                text = f"{ident}#R{frame['dlc'] or ''}"
            else:
                text = f"{ident}#{data}"
        lines.append(f"({sec}.{nsec // 1000:06d}) {iface} {text}\n")
    return lines


def recorded_channel_name(recording: Any) -> str | None:
    """The channel name ``canloop dump`` printed for the bus this recording was made on (``udpmc0`` on
    udp_multicast, the interface on SocketCAN: :func:`canloop.busconf.busio.log_channel_name`), or None when
    the recording does not say which bus it was."""
    from canloop.busconf.busio import channel_name_of

    bus = recording.metadata.get("bus")
    if not isinstance(bus, dict) or not isinstance(bus.get("interface"), str):
        return None
    name = channel_name_of(bus["interface"], bus.get("channel"))
    return name if _IFACE_NAME.match(name) else None


def export_candump(recording: Any, path: Path, channel: str | None = None) -> dict[str, Any]:
    """The frames as a ``candump -L`` log, channel named as ``canloop dump`` names it (unless ``channel``)."""
    channel = channel or recorded_channel_name(recording)
    lines = candump_lines(recording.frames, channel)
    _write_atomically(path, lambda stream: stream.writelines(lines))
    shown = channel or (lines[0].split()[1] if lines else "vcan0")
    return {"path": str(path), "frames": len(lines), "channel": shown}


def _open_bus(spec: str) -> tuple[Any, str]:
    """The bus for ``--to-bus`` and its SPEC, resolved and opened the one way canloop opens buses
    (:func:`canloop.busconf.config.load_bus_config` and :func:`canloop.busconf.busio.open_bus`: udp_multicast only with
    hop limit 0, so a replay stays on this host). ``spec`` is a ``--bus`` SPEC (``virtual:NAME``,
    ``socketcan:vcan0``, ``udp_multicast``, ``auto``), or ``""``: the live run's bus
    (:func:`canloop.realtime.launcher.bus_of_live_run`)."""
    from canloop.busconf.config import load_bus_config
    from canloop.busconf.busio import open_bus

    try:
        if spec == "":
            from canloop.realtime.launcher import bus_of_live_run

            config = bus_of_live_run(load_bus_config(None), "replay")
            return open_bus(config), config.spec()
        return open_bus(load_bus_config(spec)), spec
    except InputError as err:
        message = str(err)
        raise InputError(message.replace("--bus ", "--to-bus ", 1) if message.startswith("--bus ")
                         else f"--to-bus {spec!r}: {message}") from None


def replay_to_bus(recording: Any, bus: Any, speed: float = 1.0) -> dict[str, Any]:
    """Send the recorded frames onto ``bus`` at their recorded spacing divided by ``speed`` (python-can's
    MessageSync, as ``can.player`` and canplayer do). Returns what was sent and how long it took."""
    import time

    import can

    messages = recording.can_messages()
    for message in messages:
        message.timestamp = message.timestamp / speed
        message.channel = None
        message.is_rx = False
    start = time.perf_counter()
    sent = 0
    for message in can.MessageSync(messages, timestamps=True, skip=3600.0):
        bus.send(message)
        sent += 1
    from canloop.realtime.clock import emulated_cpu

    return {"frames_sent": sent, "wall_s": time.perf_counter() - start, "speed": speed, "emulated_cpu": emulated_cpu()}


def write_plots(recording: Any, directory: Path) -> list[str]:
    """y, r, u against time and injected against actual delay, as PNGs in ``directory``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    samples = [s for s in recording.samples if s["t_sample_s"] is not None]
    t = [s["t_sample_s"] for s in samples]

    def series(name: str) -> list[float]:
        return [math.nan if s[name] is None else s[name] for s in samples]

    written = []
    from canloop.analysis.figures import legend_outside

    fig, (ax_y, ax_u) = plt.subplots(2, 1, sharex=True, figsize=(8, 5), layout="constrained")
    ax_y.step(t, series("r"), where="post", label="r", color="k", linewidth=1)
    ax_y.plot(t, series("y"), ".-", label="y", markersize=3)
    ax_y.set_ylabel("output")
    legend_outside(ax_y)
    ax_u.step(t, series("u"), where="post", label="u", color="C1")
    ax_u.set_ylabel("control u")
    ax_u.set_xlabel("experiment time (s)")
    legend_outside(ax_u)
    fig.suptitle(recording.path.name)
    written.append(_save_figure(fig, directory / "replay_signals.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5), layout="constrained")
    k = [s["k"] for s in samples]
    ax.plot(k, [v * 1e3 for v in series("tau_injected_s")], "o", markersize=3, label="injected tau_k")
    ax.plot(k, [v * 1e3 for v in series("actuation_delay_s")], "x", markersize=3, label="actual t_act - t_k")
    ax.set_xlabel("sample k")
    ax.set_ylabel("sampling-to-actuation delay (ms)")
    legend_outside(ax)
    written.append(_save_figure(fig, directory / "replay_delays.png"))
    plt.close(fig)
    return written


def _save_figure(fig: Any, path: Path) -> str:
    _write_atomically(path, lambda stream: fig.savefig(stream, format="png", dpi=110, bbox_inches="tight"),
                      mode="wb")
    return str(path)


# --- command -------------------------------------------------------------------------------------------------


def _format_stats(stats: dict[str, float | None], keys: tuple[str, ...], unit: str = "ms") -> str:
    """``mean 89.300 ms, std 89.677 ms``: each value with its unit (every delay and time error is in ms)."""
    return ", ".join(f"{key} {'-' if stats[key] is None else f'{stats[key]:.3f} {unit}'}" for key in keys)


def _counts(counts: dict[str, int]) -> str:
    """``{'duplicate': 117, 'stale': 120}`` as ``117 duplicate, 120 stale`` (``none`` when empty)."""
    return ", ".join(f"{count} {name}" for name, count in counts.items()) or "none"


def heartbeat_line(hb: dict[str, Any]) -> str:
    if not hb["nodes"]:
        return "none recorded"
    counts = ", ".join(f"{node} {info['count']}" for node, info in hb["nodes"].items())
    gaps = [info["max_gap_s"] for info in hb["nodes"].values() if info["max_gap_s"] is not None]
    text = f"{counts} (one per {hb['period_s']:g} s of experiment time"
    text += f", largest gap {max(gaps):.2f} s)" if gaps else ")"
    lost = []
    for loss in hb["lost"]:
        since = "the start" if loss["last_s"] is None else f"t = {loss['last_s']:.2f} s ({loss['last_state']})"
        until = "the end of the recording" if loss["until_s"] is None else f"t = {loss['until_s']:.2f} s"
        lost.append(f"{loss['node']} silent from {since} to {until}")
    if lost:
        text += "; lost: " + "; ".join(lost)
    not_stopped = [node for node, info in hb["nodes"].items() if info["last_state"] != "Stopped"]
    if not lost and not not_stopped:
        text += "; every node's last was Stopped"
    elif not_stopped and not lost:
        text += f"; last state not Stopped: {', '.join(not_stopped)}"
    if hb["never_heard"]:
        text += f"; never heard: {', '.join(hb['never_heard'])}"
    return text


def _human(report: dict[str, Any]) -> str:
    from canloop.realtime.clock import EMULATED_TIMING_NOTE

    rec = report["recovered"]
    status = "complete" if rec["complete"] else f"TRUNCATED at byte {rec['truncated_at_bytes']} of {rec['bytes']}"
    ise = "-" if report["ise"] is None else f"{report['ise']:.4f}"
    ise_rec = "-" if report["ise_recorded"] is None else f"{report['ise_recorded']:.4f}"
    from canloop.config.experiment import ise_partial_note

    partial = ise_partial_note(report["ise_coverage"], tuple(report["ise_window_s"]))
    frames = report["frames"]
    faults = report["faults"]
    network = ""
    if report.get("network_loop"):
        network = f" (loop {report['network_loop']} of the network)"
    lines = [
        f"recording   {report['file']}{network}: {status}; {rec['messages']} messages in {rec['chunks']} chunks "
        "recovered",
        *([f"network     {len(report['network_loops'])} loops ({', '.join(report['network_loops'])}): "
           "--network-loop LOOP for one loop's samples and frames"]
          if report.get("network_loops") and not report.get("network_loop") else []),
        f"samples     {report['samples']} (h = {report['h_s'] * 1e3:.4g} ms, from the {report['h_source']})",
        f"ISE         {ise} over t = {report['ise_window_s'][0]:g}..{report['ise_window_s'][1]:g} s "
        f"(window from the {report['ise_window_source']}){partial}; running ISE recorded by the nodes: {ise_rec}",
        f"delay       injected {_format_stats(report['delay_injected_ms'], ('mean', 'std'))}; "
        f"actual {_format_stats(report['delay_actual_ms'], ('mean', 'std'))}",
        f"actuation error  {_format_stats(report['actuation_error_ms'], ('median', 'p99', 'max'))}",
        f"sampling jitter  {_format_stats(report['sampling_jitter_ms'], ('median', 'p99', 'max'))}",
        *([f"note        {EMULATED_TIMING_NOTE}"] if report.get("emulated_cpu") else []),
        f"frames      {frames['total']} recorded, {frames['lost']} lost ({frames['lost_measurement']} measurement, "
        f"{frames['lost_control']} control), {frames['rejected']} rejected; "
        + ", ".join(f"{name} {count}" for name, count in frames["by_message"].items()),
        f"            refused by the codec as an observer: {_counts(frames['invalid'])}; sequence gaps: "
        f"{_counts({name: count for name, count in frames['sequence_gaps'].items() if count})}",
        f"faults      overruns {report['overruns']}, watchdog trips {faults['watchdog_trips']}, late frames "
        f"{faults['late_frames']}, restarts {faults['restarts']}",
        f"heartbeats  {heartbeat_line(report['heartbeats'])}",
    ]
    if "candump" in report:
        c = report["candump"]
        lines.append(f"candump     {c['frames']} frames written to {c['path']} (channel {c['channel']})")
    if "plots" in report:
        folder = os.path.dirname(report["plots"][0]) if report["plots"] else "-"
        lines.append(f"plots       {', '.join(os.path.basename(p) for p in report['plots'])} in {folder}")
    if "to_bus" in report:
        b = report["to_bus"]
        lines.append(f"to bus      {b['frames_sent']} frames sent to {b['bus']} in {b['wall_s']:.1f} s of wall time "
                     f"(speed {b['speed']:g})")
        if b.get("emulated_cpu"):
            lines.append(f"note        the replay's pacing: {EMULATED_TIMING_NOTE}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from canloop.config.loop import check_recording
    from canloop.recording.mcapfile import read_recording

    if not args.speed > 0 or not math.isfinite(args.speed):
        raise InputError(f"--speed {args.speed}: must be a positive number")
    if args.live is not None and args.to_bus is not None:
        raise InputError("--live and --to-bus: choose one way to replay the recording")
    from canloop.files import writable_target

    candump_path = writable_target(args.candump) if args.candump else None
    if args.plots and Path(args.plots).exists() and not Path(args.plots).is_dir():
        raise InputError(f"--plots {args.plots}: exists and is not a directory")
    if args.candump_channel is not None and not _IFACE_NAME.match(args.candump_channel):
        raise InputError(f"--candump-channel {args.candump_channel!r}: not an interface name (letters, digits, "
                         "'_.-', at most 15 characters, starting with a letter)")

    recording = read_recording(args.file, loop=args.network_loop)
    has_data = recording.frames or recording.samples or recording.events
    if not has_data and "timebase" not in recording.metadata:  # every canloop Recorder writes timebase first
        raise InputError(f"{args.file}: an MCAP file, but not a canloop recording (no /can/frames, /loop/sample "
                         "or canloop metadata in it)")
    check_recording(recording.metadata, args.loop, args.file)
    report = summarize(recording)
    live = _open_live(args) if (args.live is not None or args.live_host is not None) else None  # fails first
    if candump_path is not None:
        report["candump"] = export_candump(recording, candump_path, args.candump_channel)
    if args.plots:
        report["plots"] = write_plots(recording, Path(args.plots))
    if args.to_bus is not None:
        bus, spec = _open_bus(args.to_bus)
        try:
            report["to_bus"] = {"bus": spec, **replay_to_bus(recording, bus, args.speed)}
        finally:
            bus.shutdown()

    if args.json:
        json.dump(report, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
    else:
        print(_human(report))
    sys.stdout.flush()
    if live is not None:
        return _serve_live(live, recording.path, args.speed)
    return 0


def _open_live(args: argparse.Namespace) -> Any:
    from canloop.recording.live import DEFAULT_HOST, DEFAULT_PORT, LiveServer

    host = args.live_host or DEFAULT_HOST
    return LiveServer(host, DEFAULT_PORT if args.live is None else args.live)


def _serve_live(server: Any, path: Path, speed: float) -> int:
    """Wait for a Foxglove client, send it the recording at its recorded timing, then serve until Ctrl-C."""
    import signal
    import time

    from canloop.recording.live import advertise_recording, is_loopback, publish_recording

    stop = {"now": False}

    def on_signal(_signum: int, _frame: Any) -> None:
        stop["now"] = True

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    say = lambda text: print(f"canloop replay: {text}", file=sys.stderr, flush=True)  # noqa: E731
    try:
        where = "this machine only" if is_loopback(server.host) else \
            f"ANY machine that reaches {server.host} (bound on purpose with --live-host)"
        say(f"live view: {server.url} (reachable from {where}); waiting for a Foxglove client to subscribe "
            "(in Foxglove: Open connection, Foxglove WebSocket, that URL; Ctrl-C to stop)")
        messages = advertise_recording(server, path)
        while not stop["now"] and not server.wait_for_subscriber(0.2):
            pass
        if stop["now"]:
            return 0
        sent = publish_recording(server, messages, speed, should_stop=lambda: stop["now"])
        say(f"sent {sent} messages of {path} at {speed:g}x their recorded timing; serving until Ctrl-C")
        while not stop["now"]:
            time.sleep(0.2)
        return 0
    finally:
        server.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
