"""The real-process fault scenarios (canloop faults --processes): five OS processes on udp_multicast (hop limit 0)
at 10x real time; a node SIGKILLed with and without restart, an intruder process against the running loop."""

from __future__ import annotations

import math

import pytest

from canloop.config.experiment import ExperimentConfig
from canloop.faults.processes import _free_port, run_process_scenarios

pytestmark = pytest.mark.processes


def test_sigkill_is_named_and_the_rest_stops_cleanly():
    """Behaviour only: the killed node is named with its signal, nothing is left running, the recording holds
    everything up to the fault. How fast it is named (within a period, on a quiet machine) is a wall-clock
    figure: the campaign reports it (``detected`` and ``detection_latency_wall_s``), this test does not race it."""
    (row,) = run_process_scenarios(ExperimentConfig(duration_s=20.0), names=["process-kill-stop"])
    d = row["details"]
    assert row["injected"] == 1, d
    assert d["outcome"] == "node_failed" and d["left_running"] == []
    assert any("controller" in f and "SIGKILL" in f for f in d["failures"])
    assert d["detection_latency_wall_s"] is not None and d["detection_latency_wall_s"] >= 0  # named, after the kill
    assert d["last_sample_with_u"] >= int(d["t_kill_s"] / 0.33) - 2  # recorded up to the fault
    assert row["records_lost"] == 0, row["checks"]
    assert all(ok for check, ok in row["checks"].items() if check != "detected_within_a_period"), row["checks"]


def test_restart_and_intruder_process_against_the_running_loop():
    bus = f"udp_multicast,port={_free_port()}"  # a bus given (as --bus socketcan:vcan0 is in the guest)
    rows = {r["name"]: r for r in run_process_scenarios(ExperimentConfig(), bus=bus,
                                                         names=["process-kill-restart", "process-intruder"])}
    restart = rows["process-kill-restart"]
    assert restart["details"]["restarts"] == 1 and restart["details"]["outcome"] == "completed"
    assert restart["details"]["watchdog_trips"] >= 1  # the outage was covered by the actuator's watchdog
    # safety and liveness are behaviour; the ISE bound depends on how long the restart takes on a loaded machine,
    # so it is reported by the campaign, not asserted here
    timed = ("ise_bounded", "detected_within_a_period")  # wall-clock figures: the campaign reports them
    assert all(ok for check, ok in restart["checks"].items() if check not in timed), restart["checks"]
    assert math.isfinite(restart["ise"])
    intruder = rows["process-intruder"]
    assert intruder["details"]["bus"] == restart["details"]["bus"] == bus
    sent = [e["sent"] for e in intruder["details"]["intruders"]]
    assert sent == [40, 40] and all(e["multicast_hops"] == 0 for e in intruder["details"]["intruders"])
    assert intruder["details"]["actuator_rejected"].get("crc_mismatch") == 40  # the forged ones
    assert intruder["detected"] == intruder["injected"] == 80
    assert intruder["records_lost"] == 0
    assert all(ok for check, ok in intruder["checks"].items() if check not in timed), intruder["checks"]


def test_an_unpaced_flood_does_not_take_the_loop():
    """process-flood-unpaced: an intruder process sends Interference frames as fast as its host can (--rate 0)
    for 0.3 s of wall time against the running loop. Behaviour: the run completes, every sample is recorded,
    no flood frame is applied (the actuator consumes Control only), and the ISE is a finite result. The ISE
    bound and how many frames the flood sent depend on the machine's load: the campaign reports them."""
    (row,) = run_process_scenarios(ExperimentConfig(), names=["process-flood-unpaced"])
    d = row["details"]
    assert d["outcome"] == "completed", d
    assert d["flood_frames"] > 0 and all(e["returncode"] == 0 for e in d["intruders"])
    assert row["records_lost"] == 0 and row["checks"]["recording_readable"]
    assert d["actuator_rejected"] == {}  # nothing reached the actuator's checks: filtered out before them
    assert math.isfinite(row["ise"])


def test_the_controller_process_predicts_a_measurement_that_is_late(tmp_path):
    """With a measurement timeout shorter than a frame's way (1 us), measurements come after their deadline:
    the controller process sends u(k) from the predicted y(k), drops the real one as late, and the run
    completes with every sample recorded; the recording says so in the controller's events."""
    import json

    from harness import canloop

    record = tmp_path / "tmo.mcap"
    proc = canloop("run", "--measurement-timeout", "0.000001", "--speed", "10", "--duration", "10", "--record",
                   record, "--run-dir", tmp_path / "run", timeout=180)
    assert proc.returncode == 0, proc.stderr
    done = canloop("replay", record, "--json")
    rep = json.loads(done.stdout)
    events = rep["events"]["controller"]
    # every measurement comes after its deadline, so u(k) is predicted for two samples in three (at most
    # reentry_gap - 1 in a row) and each predicted sample's real measurement is dropped as late; how late the
    # process read the frame does not matter (a frame read after its deadline is late, as in the simulation)
    assert events.get("measurement_predicted", 0) >= 10, rep["events"]
    assert events["late_after_prediction"] == events["measurement_predicted"], rep["events"]
