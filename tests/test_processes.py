"""The five processes (plant, recorder, sensor, controller, actuator) over udp_multicast (hop limit 0), started the
way a user starts them (scripts/up.sh, canloop run), at a high speed factor.

Each test gets its own UDP port, so runs of other test files on the same host never hear each other's frames.
Orphans are looked for in /proc: any process whose command line names the test's run directory.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
from pathlib import Path

import pytest
from harness import CANLOOP, canloop, start_canloop

from canloop.realtime.clock import PROCESS_TITLES
from canloop.diagnosis import cases as diagnose_cases
from canloop.recording.mcapfile import read_recording

pytestmark = pytest.mark.processes

ROOT = Path(__file__).resolve().parents[1]
NODES = ("plant", "recorder", "sensor", "controller", "actuator")
# the speed of the runs that are diagnosed: at speed S the loop's own computation delay (about 2.5 ms of wall time)
# and a loaded machine's scheduling lateness are S times longer in experiment time
RIG_SPEED = 5.0


def _bus() -> str:
    return f"udp_multicast,port={random.randint(44000, 60000)}"


def node_processes(run_dir: Path) -> dict[int, tuple[str, str]]:
    """pid -> (comm, command line) of every live process whose command line names ``run_dir``."""
    found = {}
    needle = str(run_dir)
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as fh:
                cmdline = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
            with open(f"/proc/{entry}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
            with open(f"/proc/{entry}/comm") as fh:
                comm = fh.read().strip()
        except OSError:
            continue
        if needle in cmdline and state != "Z":
            found[int(entry)] = (comm, cmdline)
    return found


def wait_for(predicate, timeout_s: float, poll_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    return predicate()


def start(argv: list[str], run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "CANLOOP_RUNS_DIR": str(run_dir.parent)}
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def start_run(run_dir: Path, *flags: str) -> subprocess.Popen:
    """``canloop run --run-dir RUN_DIR FLAGS`` started, its runs folder the run directory's parent."""
    return start([*CANLOOP, "run", "--run-dir", str(run_dir), *flags], run_dir)


def canloop_run(run_dir: Path, *flags: str) -> subprocess.Popen:
    return start_run(run_dir, "--bus", _bus(), *flags)


def assert_no_orphans(run_dir: Path) -> None:
    left = wait_for(lambda: not node_processes(run_dir), 5.0)
    assert left, f"processes left behind: {node_processes(run_dir)}"


def test_up_sh_runs_five_named_processes_and_records_every_sample(tmp_path):
    run_dir = tmp_path / "runs" / "up"
    record = tmp_path / "loop.mcap"
    proc = start([str(ROOT / "scripts" / "up.sh"), "--speed", "20", "--duration", "40", "--seed", "1",
                  "--bus", _bus(), "--run-dir", str(run_dir), "--record", str(record)], run_dir)
    seen: dict[str, tuple[int, str]] = {}

    def all_seen():
        for pid, (comm, cmdline) in node_processes(run_dir).items():
            for name in NODES:
                if f"canloop node {name} " in cmdline and comm == PROCESS_TITLES[name]:
                    seen[name] = (pid, comm)
        return len(seen) == len(NODES) or proc.poll() is not None

    wait_for(all_seen, 120.0)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert sorted(seen) == sorted(NODES), f"seen in /proc: {seen}"  # ps shows each node by its name
    assert len({pid for pid, _ in seen.values()}) == 5  # five separate OS processes
    assert "ISE" in out and str(record) in out
    assert_no_orphans(run_dir)

    rec = read_recording(record)
    assert rec.recovered["complete"]
    assert [s["k"] for s in rec.samples] == list(range(122))
    assert all(s["t_actuation_s"] is not None and s["u"] is not None for s in rec.samples)
    by_id: dict[int, int] = {}
    for frame in rec.frames:
        by_id[frame["id"]] = by_id.get(frame["id"], 0) + 1
    assert by_id[0x110] == 122 and by_id[0x100] == 122  # one Measurement and one Control per sample
    assert set(by_id) == {0x100, 0x110, 0x701, 0x702, 0x703, 0x704}  # and the four nodes' heartbeats
    from canloop.analysis.replay import summarize

    beats = summarize(rec)["heartbeats"]
    assert beats["never_heard"] == []
    # (a heartbeat late past its timeout on a loaded machine is reported as a silence: that it is noticed is
    # tests/test_heartbeat.py's; whether this run had one is the wall clock's business, not asserted here)
    # one slot per second of a 40 s run, BootUp at 0 to Stopped after 40 s: each slot sent, or skipped (the node
    # was busy past the next slot: a loaded host), never two for one slot
    assert all(info["count"] + info["skipped"] >= 41 and info["count"] >= 20 for info in beats["nodes"].values())
    assert {node: (info["first_state"], info["last_state"]) for node, info in beats["nodes"].items()} == {
        node: ("BootUp", "Stopped") for node in ("Sensor", "Controller", "Actuator", "Monitor")}
    assert rec.metadata["config"]["seed"] == 1 and rec.metadata["speed"] == 20
    assert {name: info["pid"] for name, info in rec.metadata["nodes"].items()} == {
        name: pid for name, (pid, _) in seen.items()}
    assert rec.metadata["bus"]["interface"] == "udp_multicast" and rec.metadata["bus"]["options"]["hop_limit"] == 0
    # read back from every opened bus socket (not the configuration): no frame can leave the host
    assert rec.metadata["bus_sockets"] == {name: {"multicast_hops": 0}
                                           for name in ("recorder", "sensor", "controller", "actuator")}
    stops = {e["node"] for e in rec.events if e["kind"] == "stop"}
    assert stops == set(NODES)  # every node stopped cleanly and said so
    # the ISE printed is the recording's (canloop replay recomputes the same number)
    ise_line = next(line for line in out.splitlines() if line.startswith("ISE"))
    assert f"{summarize(rec)['ise']:.4f}" in ise_line


def test_a_killed_node_is_reported_by_name_and_the_rest_stop(tmp_path):
    run_dir = tmp_path / "runs" / "kill"
    proc = canloop_run(run_dir, "--speed", "10", "--duration", "40")
    start_file = run_dir / "start.json"
    assert wait_for(start_file.exists, 120.0), proc.communicate(timeout=10)
    import json

    pids = json.loads(start_file.read_text())["pids"]
    time.sleep(1.0)  # t0 is 0.3 s after start.json: the loop runs by now (about 2 s of experiment time)
    os.kill(pids["controller"], signal.SIGKILL)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert f"node controller (pid {pids['controller']}) killed by signal 9 (SIGKILL)" in err
    assert_no_orphans(run_dir)
    rec = read_recording(run_dir / "canloop.mcap")  # what was recorded stays readable
    assert rec.recovered["complete"]  # the recorder was stopped cleanly after the failure
    measured = [s for s in rec.samples if s["y"] is not None]
    controlled = [s for s in rec.samples if s["u"] is not None]
    assert 3 <= len(controlled) < 122
    assert len(measured) >= len(controlled)
    stops = {e["node"] for e in rec.events if e["kind"] == "stop"}
    assert "controller" not in stops and {"sensor", "actuator", "plant", "recorder"} <= stops


def test_restart_brings_a_killed_controller_back_from_its_last_estimate(tmp_path):
    """scripts/up.sh --restart: the killed controller is named, restarted, resumes from its saved estimate, and the
    loop carries on to the end; the actuator's watchdog (on with --restart) covers the outage."""
    import json

    run_dir = tmp_path / "runs" / "restart"
    # speed 4, 40 s: 10 s of wall time, so a restart that takes seconds on a loaded machine still lands in the run
    proc = start([str(ROOT / "scripts" / "up.sh"), "--speed", "4", "--duration", "40", "--restart",
                  "--bus", _bus(), "--run-dir", str(run_dir), "--json"], run_dir)
    start_file = run_dir / "start.json"
    assert wait_for(start_file.exists, 120.0), proc.communicate(timeout=10)
    started = json.loads(start_file.read_text())
    t_kill_s = 8.0  # experiment seconds: killed on the experiment's clock, not after a guessed sleep
    while time.monotonic_ns() < started["t0_ns"] + int(t_kill_s / 4 * 1e9):
        time.sleep(0.01)
    os.kill(started["pids"]["controller"], signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "node controller" in err and "killed by signal 9 (SIGKILL)" in err
    assert "restarting controller (restart 1 of at most 3)" in err
    doc = json.loads(out)
    assert doc["outcome"] == "completed"
    assert_no_orphans(run_dir)
    rec = read_recording(run_dir / "canloop.mcap")
    restarts = [e for e in rec.events if e["kind"] == "restart"]
    assert [e["node"] for e in restarts] == ["controller"]
    assert restarts[0]["detail"]["resumed_from"] == "last saved estimate"
    k_restart = restarts[0]["detail"]["k_next"]
    assert int(t_kill_s / 0.33) <= k_restart <= 121  # after the kill, inside the run (how soon: the wall clock's)
    # after the restart the loop is controlled again, to the last sample
    controlled_after = [s["k"] for s in rec.samples if s["u"] is not None and s["k"] >= k_restart]
    assert controlled_after and controlled_after[-1] == 121  # 40 s / 0.33 s: k = 0 .. 121
    # the estimate is continuous across the restart: the new controller's first recorded theta is, to the bit, the
    # one the killed controller recorded with its last control frame (the identifier waits for measured samples
    # before it updates), and that is not the nominal model a re-initialised controller would start from
    import numpy as np

    from canloop.config.experiment import ExperimentConfig
    from canloop.config.setup import LoopSetup

    by_k = {s["k"]: s for s in rec.samples}
    saved = by_k[restarts[0]["detail"]["estimate_k"]]["theta"]
    after = [by_k[k]["theta"] for k in sorted(by_k) if k >= k_restart and by_k[k]["theta"] is not None]
    assert saved is not None and after, (k_restart, restarts[0]["detail"])
    assert after[0] == saved
    nominal = LoopSetup(ExperimentConfig()).controller().theta
    assert np.abs(np.asarray(saved) - nominal).max() > 1e-2
    assert any(e["kind"] == "watchdog_trip" for e in rec.events)
    from canloop.analysis.replay import summarize

    report = summarize(rec)
    assert report["faults"]["restarts"] == 1
    # the bus shows the outage too: the controller's heartbeat stops at the kill and comes back with the restart;
    # reported as a loss when the silence outlasts the heartbeat timeout (3 periods, at least 0.5 s of wall time).
    # A controller starts in about half a second of wall time (no scipy.signal at start-up), so at speed 4 the
    # silence can be shorter than the timeout: then no loss may be reported, and a beat is still missing
    beats = report["heartbeats"]
    silence_s = beats["nodes"]["Controller"]["max_gap_s"]
    assert silence_s >= 2 * beats["period_s"]
    if silence_s > beats["timeout_s"]:
        (loss,) = beats["lost"]
        assert loss["node"] == "Controller" and loss["until_s"] is not None
        assert loss["last_s"] <= restarts[0]["t_s"] <= loss["until_s"] + 0.5
    else:
        assert beats["lost"] == []
    assert beats["nodes"]["Controller"]["last_state"] == "Stopped"


def test_ctrl_c_on_up_sh_stops_everything_and_closes_the_recording(tmp_path):
    run_dir = tmp_path / "runs" / "int"
    proc = start([str(ROOT / "scripts" / "up.sh"), "--speed", "10", "--bus", _bus(), "--run-dir", str(run_dir)],
                 run_dir)
    assert wait_for((run_dir / "start.json").exists, 120.0)
    time.sleep(0.8)
    proc.send_signal(signal.SIGINT)  # what Ctrl-C does: up.sh exec'd the launcher, so this pid is it
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted by SIGINT" in err
    assert_no_orphans(run_dir)
    rec = read_recording(run_dir / "canloop.mcap")
    assert rec.recovered["complete"] and 0 < len(rec.samples) < 122
    assert not (run_dir / "canloop.pid").exists()


def test_down_sh_stops_a_running_set(tmp_path):
    run_dir = tmp_path / "runs" / "down"
    proc = canloop_run(run_dir, "--speed", "5")
    assert wait_for((run_dir / "start.json").exists, 120.0)
    assert (run_dir / "canloop.pid").read_text().split()[0] == str(proc.pid)
    down = subprocess.run([str(ROOT / "scripts" / "down.sh")], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "CANLOOP_RUNS_DIR": str(run_dir.parent)}, timeout=60)
    assert down.returncode == 0 and f"stopping run {run_dir}" in down.stdout
    proc.communicate(timeout=30)
    assert proc.returncode == 143  # the launcher stopped on SIGTERM, after stopping its nodes
    assert_no_orphans(run_dir)
    assert read_recording(run_dir / "canloop.mcap").recovered["complete"]


def test_nodes_never_outlive_a_killed_launcher(tmp_path):
    run_dir = tmp_path / "runs" / "orphan"
    proc = canloop_run(run_dir, "--speed", "5")
    assert wait_for((run_dir / "start.json").exists, 120.0)
    assert len([pid for pid in node_processes(run_dir) if pid != proc.pid]) == 5
    time.sleep(0.8)  # into the run (t0 is 0.3 s after start.json)
    proc.kill()  # SIGKILL: the launcher cannot clean up; PR_SET_PDEATHSIG stops the nodes
    proc.communicate(timeout=10)
    assert_no_orphans(run_dir)
    rec = read_recording(run_dir / "canloop.mcap")  # the recorder closed its file on the way down
    assert rec.samples


@pytest.mark.parametrize("flags, expected", [
    (["--delay", "bogus"], "delay 'bogus': unknown"),
    (["--speed", "0"], "--speed"),
    (["--record", "x.txt"], "MCAP file"),
    (["--bus", "virtual"], "virtual bus lives inside one process"),
    (["--bus", "udp_multicast,hop_limit=1"], "hop_limit 0"),
    (["--affinity", "x-y"], "--affinity"),
])
def test_bad_input_is_one_line_and_starts_nothing(tmp_path, flags, expected):
    run_dir = tmp_path / "runs" / "bad"
    proc = canloop("run", "--run-dir", run_dir, *flags, cwd=tmp_path, timeout=60)
    assert proc.returncode == 2
    assert expected in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (run_dir / "config.json").exists()  # nothing was started


class _LoopFrames:
    """Valid Measurement frames every 0.1 s on a bus, as another run's sensor sends them."""

    def __init__(self, spec: str):
        import threading

        from canloop.busconf.busio import open_bus
        from canloop.busconf.codec import FrameCodec
        from canloop.busconf.config import load_bus_config
        from canloop.busconf.messages import Measurement

        self.bus = open_bus(load_bus_config(spec, environ={}))
        self.stop = threading.Event()
        codec = FrameCodec()

        def send() -> None:
            k = 0
            while not self.stop.wait(0.1):
                self.bus.send(codec.encode_payload(Measurement(k=k, y=0.0)))
                k += 1

        self.thread = threading.Thread(target=send, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.bus.shutdown()


def test_a_run_on_a_busy_bus_is_refused_in_one_line_unless_shared(tmp_path):
    """Another run's loop frames on the bus: `canloop run` refuses (one line naming the bus and --share-bus, exit
    2, nothing created); with --share-bus it starts and completes beside them."""
    from canloop.busconf.config import load_bus_config

    bus = _bus()
    spec = load_bus_config(bus, environ={}).spec()
    refused_dir = tmp_path / "runs" / "refused"
    shared_dir = tmp_path / "runs" / "shared"
    other = _LoopFrames(bus)
    try:
        proc = canloop("run", "--run-dir", refused_dir, "--bus", bus, "--duration", "2", "--speed", "10", timeout=60)
        assert proc.returncode == 2, proc.stderr
        (line,) = proc.stderr.strip().splitlines()
        assert f"bus {spec} is busy" in line and "Measurement" in line and "--share-bus" in line, line
        assert not refused_dir.exists()
        shared = start_run(shared_dir, "--bus", bus, "--duration", "2", "--speed", "10", "--share-bus")
        first = shared.stderr.readline()
        assert first.startswith(f"canloop: run {shared_dir}"), first  # past the check: it starts
    finally:
        other.close()
    _out, err = shared.communicate(timeout=120)
    assert shared.returncode == 0, err
    assert (shared_dir / "canloop.mcap").exists()


def test_a_run_whose_run_directory_is_up_on_the_bus_is_refused(tmp_path):
    """A live run directory on the same bus (its launcher's pid alive, its config.json naming the bus) is a busy
    bus even before its frames flow (a run still starting)."""
    import json

    bus = _bus()
    runs = tmp_path / "runs"
    up = runs / "20260101-000000-m2-rd100-s0"
    up.mkdir(parents=True)
    from canloop.busconf.config import load_bus_config

    (up / "config.json").write_text(json.dumps({"bus_spec": load_bus_config(bus, environ={}).spec()}))
    (up / "canloop.pid").write_text(f"{os.getpid()} {os.getpgid(0)}\n")
    proc = canloop("run", "--bus", bus, "--duration", "2", env={**os.environ, "CANLOOP_RUNS_DIR": str(runs)},
                   timeout=60)
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert f"run {up} is up on it" in line and "--share-bus" in line
    assert sorted(p.name for p in runs.iterdir()) == [up.name]


@pytest.mark.parametrize("delay", ["invgam", "rd100"])
def test_diagnose_finds_the_injected_delay_in_a_process_recording(tmp_path, delay):
    """A recording from the node processes with a delay sequence injected comes back fractional_delay with the
    mean of the delays the record holds (the injected ones, and later where the loop ran late: on a loaded
    machine the actuator misses some of its instants), from the recorded actuation instants; blind (y and u
    only, --ignore-t-act) invgam's still names fractional_delay. Blind rd100 is not asserted: its delays are
    uniform on [0, h], as near to "at once or a full period late" as a continuous distribution comes, and the
    per-sample delay distribution of a 40 s record supports either reading (two runs of this seed: +2.0 and
    +0.5 log likelihood for the continuous one, the margin is 1; the README's diagnosis section)."""
    import json

    import numpy as np

    run_dir = tmp_path / "runs" / f"diag-{delay}"
    proc = canloop_run(run_dir, "--speed", f"{RIG_SPEED:g}", "--delay", delay, "--seed", "2")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    acted = [s for s in read_recording(run_dir / "canloop.mcap").samples if s.get("t_actuation_s") is not None]
    recorded = np.mean([s["t_actuation_s"] - s["t_sample_s"] for s in acted])
    tolerance_s = 0.12 * 0.33  # the diagnosis's stated tolerance for the mean (diagnosis/cases.py)
    for extra in ([], ["--ignore-t-act"]) if delay != "rd100" else ([],):
        done = canloop("diagnose", run_dir / "canloop.mcap", "--json", "--no-control-gain", *extra, timeout=300)
        assert done.returncode == 0, done.stderr
        rep = json.loads(done.stdout)
        assert rep["cause"] == "fractional_delay", (extra, rep["ranking"][:3])
        if not extra:
            assert rep["extended"]["uses_t_act"]
            assert abs(rep["estimate"]["mean_s"] - recorded) < tolerance_s, rep["estimate"]


@pytest.mark.skipif(Path("/sys/class/net/vcan0").exists(), reason="the default bus here is SocketCAN vcan0")
def test_two_runs_started_at_once_on_the_default_bus_never_hear_each_other(tmp_path):
    """Issue 9: two `canloop run` with no bus flag, side by side. Each gets a udp_multicast group and port of its
    own, so each recording holds its own loop's frames and nothing else: one Measurement and one Control frame
    per sample (the issue's measurement before: about 480 frames each instead of 244)."""
    env = {**os.environ, "CANLOOP_RUNS_DIR": str(tmp_path)}
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        env.pop(key, None)
    procs = []
    for name in ("first", "second"):
        procs.append(start_canloop("run", "--run-dir", tmp_path / name, "--speed", "10", "--duration", "12", "--json",
                                   env=env))
    import json

    docs = []
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        docs.append(json.loads(out))
        assert docs[-1]["bus"]["source"]["channel"].startswith("per run")
    specs = [doc["bus"]["options"]["port"] for doc in docs], [doc["bus"]["channel"] for doc in docs]
    assert len(set(specs[0])) == 2 and len(set(specs[1])) == 2  # two buses
    for name in ("first", "second"):
        rec = read_recording(tmp_path / name / "canloop.mcap")
        by_id: dict[int, list[int]] = {}
        from canloop.busconf.codec import default_codec

        codec = default_codec()
        for msg in rec.can_messages():
            decoded = codec.decode(msg)
            by_id.setdefault(decoded.name, []).append(decoded.seq)
        n = len(rec.samples)
        assert n >= 30
        for message in ("Measurement", "Control"):
            ks = by_id.get(message, [])
            assert len(ks) == len(set(ks)) <= n, (name, message, len(ks), n)  # no frame twice: no other loop
            assert len(ks) >= n - 2, (name, message, len(ks), n)


# Issue 12: the rig's own faults, diagnosed from its recordings. Each condition is injected into a run of the node
# processes through canloop run's options and diagnosed from the MCAP alone, with the recorded actuation instants
# and blind (--ignore-t-act). RIG_SPEED: the loop's own computation delay (about 2.5 ms of wall time) is RIG_SPEED
# times longer in experiment time, so a record also holds that delay; it is a real effect of the record, and a
# delay cause named beside the injected one must be it (its mean within 0.12 h of the recorded delays' mean).
RIG_CONDITIONS = [pytest.param(flags, injected, truth, id=name)
                  for name, flags, injected, truth in diagnose_cases.RIG_CONDITIONS]


# Not in the default run (`scripts/test.sh -m rig` runs them): each asserts that every 95 % interval of a real
# process run covers the truth, which a run whose timing differs from the last fails now and then by design (in a
# run under load here, 2 of 6 failed, and passed again when run alone); coverage over many runs is a benchmark's
# figure (benchmarks/bench_rig_diagnose.py --runs N, the same rule: diagnose_cases.judge_rig).
@pytest.mark.rig
@pytest.mark.parametrize("flags, injected, truth", RIG_CONDITIONS)
def test_the_rigs_injected_condition_is_diagnosed_from_its_recording(tmp_path, flags, injected, truth):
    import json

    from canloop.config.experiment import ExperimentConfig
    from canloop.config.setup import LoopSetup

    run_dir = tmp_path / "runs" / "rig"
    proc = canloop_run(run_dir, "--speed", f"{RIG_SPEED:g}", *diagnose_cases.rig_flags(flags))
    _out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    rec = read_recording(run_dir / "canloop.mcap")
    cfg = ExperimentConfig.from_json(rec.metadata["config"])  # the recording carries the condition
    n = cfg.n_samples
    applied = [s for s in rec.samples if s.get("t_actuation_s") is not None]
    if injected == "packet_loss":
        assert cfg.bus_faults.loss == 0.2 and cfg.bus_faults.messages == ("Control",)
        lost = int(LoopSetup(cfg).lost_frames["Control"].sum())
        assert n - len(applied) == lost  # the updates the schedule drawn from the seed lost, exactly, never applied
    elif injected != "delay":
        fx = cfg.effects
        assert (fx.gain_ratio, fx.sensor_bias, fx.saturation_limit) == (
            1.3 if "--gain-ratio" in flags else 1.0, 0.2 if "--sensor-bias" in flags else 0.0,
            1.2 if "--actuator-limit" in flags else None)
    for extra in ([], ["--ignore-t-act"]):
        done = canloop("diagnose", run_dir / "canloop.mcap", "--json", *extra, timeout=300)
        assert done.returncode == 0, done.stderr
        rep = json.loads(done.stdout)
        v = diagnose_cases.judge_rig(rec, rep, injected, truth, blind=bool(extra))
        assert v.named_right, (extra, v.expect, rep["causes"], rep["ranking"][:3])
        if injected == "delay" and extra:
            # the recorded delays vary (late actuations on a loaded machine): a constant delay fitted to the
            # output is not their mean to within its interval; the benchmark's tolerance is the test
            assert all(v.within.values()), (v.expect, v.truth, v.named[v.expect])
        else:
            assert all(v.covered.values()), (extra, v.expect, v.truth, v.named.get(v.expect))
        assert v.others_ok, (extra, rep["causes"])  # anything else named is the loop's own delay
        if not extra and any(c in v.named for c in ("constant_delay", "fractional_delay", "packet_loss")):
            assert rep["extended"]["uses_t_act"]
