"""docs/foxglove-layout.json: the file is what canloop.recording.foxglove_layout writes, every panel is placed, and
every message path names a topic a recording has and a field of that topic's JSON schema, and finds values in a
recording (a path to a field that does not exist shows an empty panel in Foxglove, silently)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from canloop.recording.foxglove_layout import layout, layout_json
from canloop.recording.mcapfile import SCHEMAS, Recorder, read_recording

ROOT = Path(__file__).resolve().parents[1]
LAYOUT_FILE = ROOT / "docs" / "foxglove-layout.json"
TOPIC_SCHEMAS = {"/can/frames": "canloop.CanFrame", "/loop/sample": "canloop.LoopSample",
                 "/loop/actuation": "canloop.LoopActuation"}
PATH = re.compile(r"^(?P<topic>/[A-Za-z0-9_/]+?)(?:\.(?P<field>[a-z_]+)(?:\[(?P<index>\d+)\])?)?$")


def schema_of(topic: str) -> dict:
    if re.fullmatch(r"/nodes/[a-z]+/events", topic):
        return SCHEMAS["canloop.NodeEvent"]
    return SCHEMAS[TOPIC_SCHEMAS[topic]]


def paths(doc: dict) -> list[str]:
    found = []
    for config in doc["configById"].values():
        found += [series["value"] for series in config.get("paths", [])]
        if "topicPath" in config:
            found.append(config["topicPath"])
    return found


def leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return leaves(node["first"]) + leaves(node["second"])


def test_the_shipped_file_is_the_generators_output_and_every_panel_is_placed():
    assert LAYOUT_FILE.read_text() == layout_json()
    doc = json.loads(LAYOUT_FILE.read_text())
    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    kinds = {panel_id.split("!")[0] for panel_id in doc["configById"]}
    assert kinds == {"Plot", "StateTransitions", "RawMessages"}


def test_every_path_names_a_recorded_topic_and_a_field_of_its_schema():
    doc = layout()
    checked = 0
    for path in paths(doc):
        match = PATH.match(path)
        assert match, path
        schema = schema_of(match["topic"])
        if match["field"]:
            prop = schema["properties"].get(match["field"])
            assert prop is not None, f"{path}: no field {match['field']} in {schema['title']}"
            if match["index"] is not None:
                assert "array" in prop["type"], path
        checked += 1
    # r, y, u, the two delays, five theta terms, five nodes' events, the actuator's events, the frames
    assert checked == 2 + 1 + 2 + 5 + 5 + 1 + 1


def test_the_plotted_paths_find_numbers_in_a_process_recording(tmp_path):
    """A process run records each sample in parts (sensor: y; controller: r, u, theta): each plotted field has a
    number in some message of its topic, as Foxglove needs to draw it."""
    path = tmp_path / "parts.mcap"
    with Recorder(path, {}, t0_ns=10**18) as rec:
        rec.sample({"k": 0, "t_sample_s": 0.0, "y": 0.5, "node": "sensor"})
        rec.sample({"k": 0, "t_sample_s": 0.0, "r": 1.0, "u": 2.0, "theta": [1, 2, 3, 4, 5],
                    "node": "controller"})
        rec.sample({"k": 0, "t_sample_s": 0.0, "tau_injected_s": 0.1, "t_actuation_s": 0.11,
                    "node": "actuator"})
    import mcap.reader

    with open(path, "rb") as fh:
        messages = [(ch.topic, json.loads(m.data)) for _, ch, m in mcap.reader.make_reader(fh).iter_messages()]
    for series in (s for c in layout()["configById"].values() if "yAxisLabel" in c for s in c["paths"]):
        match = PATH.match(series["value"])
        values = [p[match["field"]] for topic, p in messages if topic == match["topic"]]
        if match["index"] is not None:
            values = [v[int(match["index"])] for v in values if v is not None]
        assert any(isinstance(v, (int, float)) for v in values), series["value"]
    assert read_recording(path).samples[0]["y"] == 0.5
