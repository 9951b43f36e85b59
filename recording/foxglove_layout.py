"""The Foxglove layout shipped with canloop (``docs/foxglove-layout.json``), written from the recording's own topics.

It opens a recording (File, Open local file: ``canloop.mcap``) or the live view (``--live``) with:

- r and y against time;
- u against time;
- the injected delay tau_k against the actual sampling-to-actuation delay t_act - t_k, against time;
- theta, the identifier's estimate (eq. 20 / eq. 21 order; theta[4] is model 2's third numerator term);
- the node events of every node as state transitions along the same time axis (overrun, rejected, watchdog_trip,
  restart, ...), and the actuator's last event in full;
- the raw frames (``/can/frames``: loop frames and the 0x701-0x704 heartbeats).

The format is the one Foxglove's "Import from file..." in the layout menu reads (``configById`` + ``layout``);
every message path is checked against the recording's JSON schemas by tests/test_layout.py, and the file in docs/
is this function's output (``python -m canloop.recording.foxglove_layout > docs/foxglove-layout.json``).
"""

from __future__ import annotations

import json
from typing import Any

from canloop.recording.mcapfile import ACTUATION_TOPIC, EVENTS_TOPIC_PREFIX, EVENTS_TOPIC_SUFFIX, FRAMES_TOPIC, \
    SAMPLE_TOPIC

#: the nodes whose events the layout shows (those of canloop.realtime.rundir.NODES, plus none other)
EVENT_NODES = ("sensor", "controller", "actuator", "plant", "recorder")
THETA_LABELS = ("a1", "a2", "b1", "b2", "b3 (model 2)")


def _series(path: str, label: str, color: str | None = None) -> dict[str, Any]:
    series = {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label}
    if color:
        series["color"] = color
    return series


def _plot(title: str, series: list[dict[str, Any]], y_label: str) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "paths": series,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "top",  # above the chart, never over the data
        "showPlotValuesInLegend": False,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
        "yAxisLabel": y_label,
    }


def _split(direction: str, first: Any, second: Any, percent: float) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percent}


def layout() -> dict[str, Any]:
    # a process run records sample k in parts (the sensor's y, the controller's r, u, theta), a virtual-time run in
    # one message: plain paths read both, a part's null fields are no points (Foxglove plots numbers only)
    panels = {
        "Plot!canloop_ry": _plot("r and y", [_series(f"{SAMPLE_TOPIC}.r", "r", "#000000"),
                                             _series(f"{SAMPLE_TOPIC}.y", "y", "#1f77b4")], "output"),
        "Plot!canloop_u": _plot("u", [_series(f"{SAMPLE_TOPIC}.u", "u", "#ff7f0e")], "control u"),
        "Plot!canloop_delay": _plot("injected against actual delay", [
            _series(f"{ACTUATION_TOPIC}.tau_injected_s", "injected tau_k (s)", "#1f77b4"),
            _series(f"{ACTUATION_TOPIC}.actuation_delay_s", "actual t_act - t_k (s)", "#d62728"),
        ], "delay (s)"),
        "Plot!canloop_theta": _plot("theta (identifier's estimate)", [
            _series(f"{SAMPLE_TOPIC}.theta[{i}]", label) for i, label in enumerate(THETA_LABELS)], "theta"),
        "StateTransitions!canloop_events": {
            "foxglovePanelTitle": "node events",
            "paths": [{"value": f"{EVENTS_TOPIC_PREFIX}{node}{EVENTS_TOPIC_SUFFIX}.kind",
                       "timestampMethod": "receiveTime", "label": node} for node in EVENT_NODES],
            "isSynced": True,
        },
        "RawMessages!canloop_actuator_events": {
            "foxglovePanelTitle": "actuator: last event",
            "topicPath": f"{EVENTS_TOPIC_PREFIX}actuator{EVENTS_TOPIC_SUFFIX}",
            "diffEnabled": False,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": False,
            "expansion": "all",
        },
        "RawMessages!canloop_frames": {
            "foxglovePanelTitle": "raw frames",
            "topicPath": FRAMES_TOPIC,
            "diffEnabled": False,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": False,
            "expansion": "all",
        },
    }
    left = _split("column", "Plot!canloop_ry",
                  _split("column", "Plot!canloop_u", "Plot!canloop_theta", 50), 34)
    right = _split("column", "Plot!canloop_delay",
                   _split("column", "StateTransitions!canloop_events",
                          _split("row", "RawMessages!canloop_actuator_events", "RawMessages!canloop_frames", 40),
                          45), 34)
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split("row", left, right, 55),
    }


def layout_json() -> str:
    return json.dumps(layout(), indent=2) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(layout_json())
