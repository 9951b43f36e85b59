"""The main configuration, for real: the loop's processes on vcan0 through python-can's socketcan, watched with
candump (issue 14).

These need vcan0 and can-utils: on a host without CAN in its kernel they skip here and run in the test guest
(scripts/vcan-vm.sh, which scripts/test.sh starts), where a skip counts as a failure (tests/conftest.py).
Python runs 10-40 times slower there than on the host, so everything here is behaviour, never timing: the
figures printed come with the emulated-CPU note.

A Python process takes 20-40 s to start in the guest, so one run of ``scripts/up.sh`` (no bus flag: it must
resolve vcan0 by itself) carries everything that involves the bus, with ``candump -L vcan0`` beside it: an
error frame and a CAN FD frame put on vcan0, a second run that must be refused, and the campaign's bus faults
(an intruder process sending forged, then replayed Control frames, and a flood of Interference frames; the
campaign itself runs on vcan0 with ``canloop faults --processes --bus socketcan:vcan0``). Then the recording is
replayed onto vcan0.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import redirect_stderr
from pathlib import Path

import can
import pytest
from harness import canloop

from canloop.recording.mcapfile import read_recording

ROOT = Path(__file__).resolve().parents[1]
VCAN0 = Path("/sys/class/net/vcan0")
CANDUMP = shutil.which("candump")
#: the main run: the paper's 40 s at half real time, ISE over the paper's whole window. An emulated CPU on a shared
#: host needs it: at twice real time a guest run overran most samples, diverged and the controller died encoding
#: u = 8e38; at real time 66 of 122 samples overran (the controller took 100-180 ms of wall time per sample)
SPEED, DURATION_S = 0.5, 40.0
#: the replay of that recording onto vcan0, faster than recorded (its timing is divided by it)
REPLAY_SPEED = 4.0
#: the bus faults during the main run (experiment seconds, intruder arguments), as the campaign's process-intruder
#: and process-flood scenarios; the listening windows span several periods (the guest's loop is late)
INTRUDERS = [(12.0, ["--mode", "forged", "--listen", "1.0", "--count", "40", "--rate", "200"]),
             (24.0, ["--mode", "replay", "--listen", "1.5", "--count", "40", "--rate", "200"]),
             (30.0, ["--mode", "flood", "--duration", "0.3"])]
STARTUP_S = float(os.environ.get("CANLOOP_STARTUP_TIMEOUT_S") or 120)

pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not VCAN0.exists(), reason="no vcan0 here (scripts/vcan.sh; on a host without CAN in its "
                                                  "kernel, scripts/vcan-vm.sh runs these in a guest)"),
    pytest.mark.skipif(CANDUMP is None, reason="candump is not installed (apt-get install can-utils)"),
    pytest.mark.timeout(1800),
]

CANDUMP_LINE = re.compile(r"^\((\d+\.\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#(#[0-9A-F])?([0-9A-F]*|R\d*)$")


def _candump(path: Path) -> subprocess.Popen:
    # -r: a receive buffer that holds the flood (a stock kernel's default keeps 278 frames); -d: say if it dropped
    proc = subprocess.Popen([CANDUMP, "-L", "-d", "-r", str(8 << 20), "vcan0"], stdout=path.open("w"),
                            stderr=subprocess.PIPE)
    time.sleep(0.5)  # candump binds before the first frame we care about
    assert proc.poll() is None, proc.stderr.read()
    return proc


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)


def _parse_candump(path: Path) -> list[dict]:
    """candump -L lines as dicts: t (seconds), channel, id, extended, fd, data (bytes)."""
    out = []
    for line in path.read_text().splitlines():
        assert not line.startswith("DROPCOUNT"), f"candump dropped frames: {line}"
        m = CANDUMP_LINE.match(line)
        assert m, f"not a candump -L line: {line!r}"
        ts, channel, ident, fd, data = m.groups()
        out.append({"t": float(ts), "channel": channel, "id": int(ident, 16), "extended": len(ident) == 8,
                    "fd": fd is not None, "data": bytes.fromhex(data)})
    return out


def _env() -> dict[str, str]:
    """No python-can environment: the bus must come from canloop's own default resolution (vcan0 exists)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}


def _wait_for(path: Path, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, f"the run ended before {path.name}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"{path} not written within {timeout_s:g} s"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def vcan_run(tmp_path_factory):
    """scripts/up.sh on vcan0 (no bus flag) with candump -L beside it; during the run an error frame and a CAN FD
    frame go onto vcan0, a second `canloop run` is attempted and the intruders of :data:`INTRUDERS` act."""
    # what the second run needs, imported before the loop starts (imports take CPU the loop needs in the guest)
    from canloop.busconf import busio  # noqa: F401
    from canloop.cli import app
    from canloop.cli.commands import run as run_command  # noqa: F401
    from canloop.realtime import drivers, launcher  # noqa: F401
    from canloop.errors import OneLineArgumentParser
    from canloop.faults import intruder
    import can.interfaces.socketcan  # noqa: F401

    base = tmp_path_factory.mktemp("vcan")
    runs = base / "runs"
    run_dir = runs / "main"
    dump = _candump(base / "candump.log")
    proc = subprocess.Popen(
        [str(ROOT / "scripts" / "up.sh"), "--speed", str(SPEED), "--duration", str(DURATION_S), "--rt", "off",
         "--affinity", "none", "--run-dir", str(run_dir)],
        cwd=ROOT, env={**_env(), "CANLOOP_RUNS_DIR": str(runs)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    sent: list = [None] * len(INTRUDERS)
    threads = []
    second: dict = {}
    try:
        _wait_for(run_dir / "start.json", STARTUP_S + 60, proc)
        t0_ns = json.loads((run_dir / "start.json").read_text())["t0_ns"]
        # the intruders: the intruder command's own parser and attack, in threads of this process (three more
        # interpreters would add a minute and a half of start-up in the guest), each told its instant
        for i, (at, args) in enumerate(INTRUDERS):
            parser = OneLineArgumentParser(prog="intruder")
            intruder.add_arguments(parser)
            parsed = parser.parse_args(["--bus", "socketcan:vcan0", "--at-monotonic-ns",
                                        str(t0_ns + int(at / SPEED * 1e9)), *args])

            def attack(i=i, parsed=parsed):
                try:
                    sent[i] = intruder.attack(parsed)
                except Exception as err:  # reported by the tests that read it
                    sent[i] = {"error": repr(err)}

            threads.append(threading.Thread(target=attack, daemon=True))
            threads[-1].start()
        with can.Bus(interface="socketcan", channel="vcan0", fd=True) as raw:  # not through open_bus: any socket
            raw.send(can.Message(arbitration_id=0x80, is_extended_id=False, is_error_frame=True, dlc=8,
                                 data=bytes(8)))
            raw.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, data=bytes(range(12))))
        while time.monotonic_ns() < t0_ns + 3 * 0.33 / SPEED * 1e9:  # loop frames on the bus
            time.sleep(0.05)
        # the second run: the command line in this process (a new interpreter takes long in the guest), with
        # another runs folder (so the bus, not the run directory, must give it away) and a run directory that
        # cannot be created (were it not refused, it would stop there instead of starting a second loop)
        other = base / "other-runs"
        other.mkdir()
        (other / "a-file").write_text("")
        stderr = io.StringIO()
        os.environ["CANLOOP_RUNS_DIR"] = str(other)
        try:
            with redirect_stderr(stderr):
                second["rc"] = app.main(["run", "--duration", "4", "--speed", "20", "--run-dir",
                                         str(other / "a-file" / "x")])
        finally:
            del os.environ["CANLOOP_RUNS_DIR"]
        second["stderr"] = stderr.getvalue()
        second["created"] = sorted(p.name for p in other.iterdir()) != ["a-file"]
        second["main_still_running"] = proc.poll() is None
        out, err = proc.communicate(timeout=STARTUP_S + 10 * DURATION_S / SPEED + 300)
        for thread in threads:
            thread.join(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        time.sleep(0.3)
        _stop(dump)
        keep = os.environ.get("CANLOOP_VCANVM_OUT")  # scripts/vcan-vm.sh brings this directory back to the host
        if keep:
            shutil.copytree(base, Path(keep) / "test_socketcan", dirs_exist_ok=True,
                            ignore=shutil.ignore_patterns("*.sock", "ready"))
    result = json.loads((run_dir / "result.json").read_text())
    return {"rc": proc.returncode, "stdout": out, "stderr": err, "result": result, "run_dir": run_dir,
            "recording": read_recording(result["recording"]), "candump": base / "candump.log", "second": second,
            "intruders": sent, "base": base}


def test_up_sh_resolves_vcan0_without_a_flag_and_completes_beside_the_simulation(vcan_run):
    result = vcan_run["result"]
    assert vcan_run["rc"] == 0, vcan_run["stderr"]
    assert result["outcome"] == "completed" and result["failures"] == []
    bus = result["bus"]
    assert (bus["interface"], bus["channel"]) == ("socketcan", "vcan0")
    assert bus["source"]["interface"].startswith("default: /sys/class/net/vcan0 exists")
    replay = result["replay"]
    assert replay["samples"] == 122 and replay["frames"]["lost"] == 0
    assert math.isfinite(result["ise"])
    ise_line = next(line for line in vcan_run["stdout"].splitlines() if line.startswith("ISE"))
    assert f"the simulation of the same run: {result['ise_simulated']:.4f}" in ise_line
    if os.environ.get("CANLOOP_IN_VCANVM"):  # timing figures printed there say where they come from
        assert result["emulated_cpu"] and "emulated CPU" in vcan_run["stdout"]
        assert vcan_run["recording"].metadata["emulated_cpu"] is True
    print(f"\nvcan0 run: {ise_line}" + ("\n(emulated CPU: behaviour, not the host's figures)"
                                        if os.environ.get("CANLOOP_IN_VCANVM") else ""))


def test_intruder_and_flood_on_vcan0_are_rejected_or_filtered_and_the_loop_completes(vcan_run):
    """The campaign's bus faults on vcan0: every forged frame fails the E2E check (crc_mismatch), every replayed
    one is stale or a duplicate; the flood of Interference frames is heard by the recorder, frame for frame, and
    by no node (the kernel filters keep it out of their sockets); nothing is lost."""
    forged, replayed, flood = vcan_run["intruders"]
    assert (forged.get("sent"), replayed.get("sent")) == (40, 40) and flood.get("sent", 0) > 0, vcan_run["intruders"]
    assert all(e["late_start_s"] < 2.0 for e in vcan_run["intruders"])  # they acted at their instant, in the run
    rejected: dict[str, int] = {}
    for event in vcan_run["recording"].events:
        if event["kind"] == "rejected":
            assert event["node"] == "actuator" and event["detail"]["id"] == "0x100", event
            rejected[event["detail"]["reason"]] = rejected.get(event["detail"]["reason"], 0) + 1
    assert rejected.get("crc_mismatch") == 40
    assert rejected.get("stale", 0) + rejected.get("duplicate", 0) == 40 and sum(rejected.values()) == 80
    frames = vcan_run["result"]["replay"]["frames"]
    assert frames["by_message"]["Interference"] == flood["sent"]
    assert frames["rejected"] == 80 and frames["lost"] == 0


def test_candump_captures_the_loop_frame_for_frame_as_recorded(vcan_run):
    """candump -L and the recorder hear the same frames with the same kernel timestamps; the two SocketCAN
    differences put on the bus during the run show: the error frame is recorded (candump shows it only with -e),
    the CAN FD frame reaches candump but no canloop socket (classic CAN)."""
    dumped = _parse_candump(vcan_run["candump"])
    recorded = vcan_run["recording"].frames
    assert {d["channel"] for d in dumped} == {"vcan0"}
    classic = [d for d in dumped if not d["fd"]]
    data_frames = [f for f in recorded if not f["is_error"]]
    assert len(data_frames) >= 2 * 122 + 80
    key = lambda f: (f["id"], f["is_extended"], base64.b64decode(f["data"]))  # noqa: E731
    # what the recorder heard: the same frames as candump with the same kernel timestamps (candump prints them
    # truncated to the microsecond, the recording keeps a float), in timestamp order; candump ran before and after
    # the recorder, so the recording is a stretch of candump's log. (Not in candump's printing order: on two CPUs
    # vcan delivers frames to the sockets in an order that can differ from their timestamps' by a few ms, and
    # both readers saw the same inversion; the recording keeps the timestamps' order.) The recorder's own
    # heartbeats (recorded as sent, at its clock) are among candump's frames too.
    heard = sorted((f for f in data_frames if f["direction"] == "rx"), key=lambda f: f["bus_timestamp_s"])
    own = {key(f) for f in data_frames if f["direction"] == "tx"}
    theirs = sorted((d for d in classic if (d["id"], d["extended"], d["data"]) not in own), key=lambda d: d["t"])
    start = [(d["id"], d["extended"], d["data"]) for d in theirs].index(key(heard[0]))
    stretch = theirs[start:start + len(heard)]
    assert [(d["id"], d["extended"], d["data"]) for d in stretch] == [key(f) for f in heard]
    assert max(abs(d["t"] - f["bus_timestamp_s"]) for d, f in zip(stretch, heard)) < 2e-6
    assert own <= {(d["id"], d["extended"], d["data"]) for d in classic}
    # and each frame is recorded at that instant (in experiment time: t0 + (timestamp - t0) x speed), so the
    # recording's order is the bus's even when the recorder reads late
    t0 = vcan_run["recording"].metadata["clock"]["t0_wall_ns"] / 1e9
    assert max(abs(f["log_time_ns"] / 1e9 - (t0 + (f["bus_timestamp_s"] - t0) * SPEED)) for f in heard) < 1e-3
    assert [(d["id"], len(d["data"])) for d in dumped if d["fd"]] == [(0x123, 12)]
    assert [(f["id"], f["is_error"]) for f in recorded if f["is_error"]] == [(0x80, True)]
    assert not [e for e in vcan_run["recording"].events if e["kind"] == "rejected"
                and e["detail"]["id"] in ("0x080", "0x123")]  # neither reached a node


def test_candump_log_decodes_with_cantools_as_the_recording_holds(vcan_run):
    """`python -m cantools decode busconf/canloop.dbc` on candump's log: every Measurement and Control frame decodes
    to the k and y or u canloop's codec reads from the same bytes, and for the loop's own frames (the ones that
    pass the E2E check) to the y and u the recording holds for that sample."""
    from canloop.busconf.codec import FrameCodec, FrameRejected

    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                           str(ROOT / "busconf" / "canloop.dbc")],
                          stdin=vcan_run["candump"].open(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    codec = FrameCodec()
    samples = {s["k"]: s for s in vcan_run["recording"].samples}
    checked = {"Measurement": set(), "Control": set()}
    for line in proc.stdout.splitlines():
        m = re.match(r"^\((\d+\.\d+)\) vcan0 (1[01]0)#([0-9A-F]{16}) :: (Measurement|Control)\((.*)\)$", line)
        if not m:
            continue
        name, fields = m.group(4), dict(part.split(": ") for part in m.group(5).split(", "))
        signal_name = "y" if name == "Measurement" else "u"
        value = float(fields[signal_name])
        msg = can.Message(arbitration_id=int(m.group(2), 16), is_extended_id=False, data=bytes.fromhex(m.group(3)))
        try:
            ours = codec.decode(msg)
        except FrameRejected:
            continue  # the forged frames: cantools decodes them too (it checks no CRC)
        assert ours.name == name and ours.signals["k"] == int(fields["k"])
        assert value == pytest.approx(ours.signals[signal_name], rel=1e-7, abs=1e-30)
        k = int(fields["k"])
        assert value == pytest.approx(samples[k][signal_name], rel=1e-6, abs=1e-12), (name, k)
        checked[name].add(k)
    assert sorted(checked["Measurement"]) == list(range(122)) == sorted(checked["Control"])


def test_a_second_run_on_the_busy_vcan0_is_refused_in_one_line(vcan_run):
    second = vcan_run["second"]
    assert second["main_still_running"], "the second run came after the first had ended: nothing was tested"
    assert second["rc"] == 2
    (line,) = second["stderr"].strip().splitlines()
    assert line.startswith("canloop run: error: bus socketcan:vcan0 is busy: another canloop run's frames"), line
    assert "--share-bus" in line and not second["created"]


def test_replay_to_vcan0_puts_the_recording_back_at_its_recorded_timing(vcan_run, tmp_path):
    """`canloop replay REC --to-bus socketcan,vcan0` (python-can's order) with candump beside: the recorded frames
    come back in order, paced over the recorded span (divided by --speed). How late they are is printed: in the
    emulated guest that is not a timing figure."""
    rec = vcan_run["recording"]
    dump_log = tmp_path / "replayed.log"
    dump = _candump(dump_log)
    try:
        proc = canloop("replay", rec.path, "--to-bus", "socketcan,vcan0", "--speed", REPLAY_SPEED, "--json",
                       timeout=STARTUP_S + 10 * DURATION_S / SPEED + 300)
        time.sleep(0.3)
    finally:
        _stop(dump)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["to_bus"]["frames_sent"] == len(rec.frames)
    dumped = [d for d in _parse_candump(dump_log) if not d["fd"]]
    sent = [f for f in rec.frames if not f["is_error"]]  # (candump shows error frames only with -e)
    assert [(d["id"], d["data"]) for d in dumped] == [(f["id"], base64.b64decode(f["data"])) for f in sent]
    t0_rec, t0_dump = sent[0]["log_time_ns"] / 1e9, dumped[0]["t"]
    # paced, not as fast as it can: the replay spans the recorded time (python-can's MessageSync anchors its
    # schedule at its start, not at the first frame's send, so a frame may be a few ms "early" against the first)
    span_recorded = (sent[-1]["log_time_ns"] - sent[0]["log_time_ns"]) / 1e9 / REPLAY_SPEED
    assert dumped[-1]["t"] - t0_dump >= 0.95 * span_recorded
    late_ms = [((d["t"] - t0_dump) - (f["log_time_ns"] / 1e9 - t0_rec) / REPLAY_SPEED) * 1e3
               for d, f in zip(dumped, sent)]
    late_ms.sort()
    print(f"\nreplay onto vcan0: {len(dumped)} frames over {dumped[-1]['t'] - t0_dump:.1f} s (recorded "
          f"{span_recorded:.1f} s); against the first frame: median {late_ms[len(late_ms) // 2]:.2f} ms, max "
          f"{late_ms[-1]:.2f} ms" + (" (emulated CPU: not a timing figure)" if os.environ.get("CANLOOP_IN_VCANVM")
                                    else ""))
