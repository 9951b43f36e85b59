"""The network file (TOML) ``canloop network FILE.toml`` reads: nodes, their tasks, the loops placed on them, the
background frames and the bus. Shipped examples are in the repository's ``networks/``.

::

    name = "paper_busy_controller"        # optional (default: the file's stem)
    description = "..."                   # optional
    duration_s = 40.0                     # optional: every loop's experiment length (default 40 s, section 5)
    seed = 0                              # optional: execution-time draws, sporadic and jittered frames

    [bus]
    bitrate_bps = 500000                  # required
    stuffing = "worst"                    # or "exact" (background frames' payload; loops' frames stay worst)

    [nodes.ecu_ctrl]                      # one table per node; the key is its name
    scheduler = "fp"                      # "fp" (fixed priority, preemptive) or "edf"
    drift_ppm = 0.0                       # its clock runs this fast (parts per million; negative: slow)

    [[tasks]]                             # a node's other tasks
    name = "logger"
    node = "ecu_ctrl"
    period_s = 0.05                       # periodic (in its node's clock) ...
    offset_s = 0.0
    # released_by = "wheel_speed"         # ... or released by a frame's reception
    exec_s = "uniform:0.002,0.02"         # a number (fixed) or "uniform:LOW,HIGH"; LOW > 0
    priority = 1                          # fp: lower number = higher priority, unique on the node
    # deadline_s = 0.05                   # relative deadline (EDF's key; default the period)

    [[frames]]                            # background traffic
    name = "wheel_speed"
    id = 0x100                            # 11-bit identifier, unique on the bus
    dlc = 8
    period_s = 0.01                       # periodic (queued at offset + i period + U(0, jitter_s)) ...
    # min_interarrival_s = 0.05           # ... or sporadic (min + exponential, mean mean_interarrival_s)
    # mean_interarrival_s = 0.2
    # data = "0011223344556677"           # the payload exact stuffing counts (default: random per instance)

    [[loops]]
    name = "servo"
    file = "../loops/paper.toml"          # a loop file (relative to this file)
    model = 2                             # 1 or 2 (the paper's models)
    compensator = "none"                  # "none" or "buffered" ("measured" needs its reports on this bus)
    measurement_id = 0x10                 # the identifiers of its Measurement and Control frames
    control_id = 0x11
    offset_s = 0.0                        # the sensor task's first release (its node's clock)
    # extra_delay = "rd75"                # optional: a delay spec added on top of the emergent one
    sensor = {node = "ecu_s", priority = 1, exec_s = 0.0005}
    controller = {node = "ecu_ctrl", priority = 2, exec_s = "uniform:0.005,0.01"}
    actuator = {node = "ecu_a", priority = 1, exec_s = 0.0002}

A loop's tasks are named ``LOOP.sensor``, ``LOOP.controller``, ``LOOP.actuator`` and its frames
``LOOP.Measurement``, ``LOOP.Control`` (DLC from busconf/canloop.dbc). The sensor task is periodic with the
loop's h; the controller task is released by the Measurement frame, the actuator task by the Control frame.
Every mistake (an unknown key, a task on a node that does not exist, two frames with one identifier, a loop file
that does not load, ...) is one :class:`~canloop.errors.InputError` naming the file and the key.
"""

from __future__ import annotations

import math
from pathlib import Path

from canloop.errors import InputError

from .model import SCHEDULERS, ExecTime, Frame, LoopPlacement, Network, Node, Task

_TOP = {"name", "description", "duration_s", "seed", "bus", "nodes", "tasks", "frames", "loops"}
_BUS = {"bitrate_bps", "stuffing"}
_NODE = {"scheduler", "drift_ppm"}
_TASK = {"name", "node", "period_s", "offset_s", "released_by", "exec_s", "priority", "deadline_s"}
_FRAME = {"name", "id", "dlc", "period_s", "offset_s", "jitter_s", "min_interarrival_s", "mean_interarrival_s",
          "data"}
_LOOP = {"name", "file", "model", "compensator", "measurement_id", "control_id", "offset_s", "extra_delay",
         "sensor", "controller", "actuator"}
_LOOP_TASK = {"node", "priority", "exec_s", "deadline_s"}
NETWORK_COMPENSATORS = ("none", "buffered")
STUFFING = ("worst", "exact")


def read_network(path: str | Path) -> Network:
    """The network file at ``path`` (module docstring); a bad file is one InputError naming it and the key."""
    from canloop.files import read_toml

    path = Path(path)
    where = str(path)
    doc = read_toml(path, where, f"{where}: no such network file (examples in networks/)")
    return parse_network(doc, where, path.parent, path.stem)


def _known(table, keys: set, where: str) -> dict:
    if not isinstance(table, dict):
        raise InputError(f"{where}: must be a table")
    unknown = sorted(set(table) - keys)
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(keys))})")
    return table


def _number(value, where: str, *, positive: bool = False, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: {value!r} is not a finite number")
    if positive and not value > 0:
        raise InputError(f"{where}: {value!r} must be > 0")
    if minimum is not None and value < minimum:
        raise InputError(f"{where}: {value!r} must be >= {minimum:g}")
    return float(value)


def _integer(value, where: str, low: int | None = None, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(f"{where}: {value!r} is not an integer")
    if (low is not None and value < low) or (high is not None and value > high):
        raise InputError(f"{where}: {value!r} must be in [{low}, {high}]")
    return value


def _name(value, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise InputError(f"{where}: a name must be a non-empty string, got {value!r}")
    return value


def parse_exec(value, where: str) -> ExecTime:
    """``exec_s``: a number (fixed) or ``uniform:LOW,HIGH``; every value > 0."""
    if isinstance(value, str):
        kind, _, rest = value.partition(":")
        parts = rest.split(",")
        try:
            low, high = (float(v) for v in parts) if kind == "uniform" and len(parts) == 2 else (math.nan,) * 2
        except ValueError:
            low = high = math.nan
        if not (math.isfinite(low) and math.isfinite(high) and 0 < low <= high):
            raise InputError(f"{where}: {value!r}: use a number of seconds > 0 or uniform:LOW,HIGH with "
                             "0 < LOW <= HIGH, e.g. uniform:0.001,0.003")
        return ExecTime(low, high)
    v = _number(value, where, positive=True)
    return ExecTime(v, v)


def parse_network(doc: dict, where: str = "network", base: Path = Path("."), default_name: str = "network") \
        -> Network:
    """A network from a network file's document; loop files are found relative to ``base``."""
    _known(doc, _TOP, where)
    name = _name(doc.get("name", default_name), f"{where}: name")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{where}: description must be a string")
    duration_s = _number(doc.get("duration_s", 40.0), f"{where}: duration_s", positive=True)
    seed = _integer(doc.get("seed", 0), f"{where}: seed", 0)
    if "bus" not in doc:
        raise InputError(f"{where}: [bus] is missing (bitrate_bps = 500000, for instance)")
    bus = _known(doc["bus"], _BUS, f"{where}: [bus]")
    if "bitrate_bps" not in bus:
        raise InputError(f"{where}: [bus] bitrate_bps is missing")
    bitrate = _number(bus["bitrate_bps"], f"{where}: [bus] bitrate_bps", positive=True)
    stuffing = bus.get("stuffing", "worst")
    if stuffing not in STUFFING:
        raise InputError(f"{where}: [bus] stuffing {stuffing!r}: use one of {', '.join(STUFFING)}")

    nodes: dict[str, Node] = {}
    node_doc = doc.get("nodes", {})
    if not isinstance(node_doc, dict):
        raise InputError(f"{where}: nodes must be tables, [nodes.NAME]")
    for node_name, table in node_doc.items():
        at = f"{where}: [nodes.{node_name}]"
        _known(table, _NODE, at)
        sched = table.get("scheduler", "fp")
        if sched not in SCHEDULERS:
            raise InputError(f"{at} scheduler {sched!r}: use one of {', '.join(SCHEDULERS)}")
        drift = _number(table.get("drift_ppm", 0.0), f"{at} drift_ppm")
        if abs(drift) >= 1e5:
            raise InputError(f"{at} drift_ppm {drift!r}: a clock drift must be below 100000 ppm in size")
        nodes[node_name] = Node(node_name, sched, drift)

    tasks: dict[str, Task] = {}
    frames: dict[str, Frame] = {}
    ids: dict[int, str] = {}

    def add_frame(frame: Frame, at: str) -> None:
        if frame.name in frames:
            raise InputError(f"{at}: a frame named {frame.name!r} exists already")
        if frame.can_id in ids:
            raise InputError(f"{at}: identifier 0x{frame.can_id:X} is also frame {ids[frame.can_id]!r}'s "
                             "(CAN arbitration needs one identifier per frame)")
        ids[frame.can_id] = frame.name
        frames[frame.name] = frame

    def add_task(task: Task, at: str) -> None:
        if task.node not in nodes:
            known = ", ".join(nodes) or "none"
            raise InputError(f"{at}: node {task.node!r} does not exist (nodes: {known})")
        if task.name in tasks:
            raise InputError(f"{at}: a task named {task.name!r} exists already")
        if nodes[task.node].scheduler == "fp":
            for other in tasks.values():
                if other.node == task.node and other.priority == task.priority:
                    raise InputError(f"{at}: priority {task.priority} is also task {other.name!r}'s on node "
                                     f"{task.node!r} (fixed priorities must be unique on a node)")
        tasks[task.name] = task

    frame_docs = doc.get("frames", [])
    if not isinstance(frame_docs, list):
        raise InputError(f"{where}: frames must be an array of tables, [[frames]]")
    for i, table in enumerate(frame_docs):
        at = f"{where}: frames[{i}]"
        _known(table, _FRAME, at)
        fname = _name(table.get("name"), f"{at} name")
        at = f"{where}: frames[{i}] ({fname})"
        if "id" not in table:
            raise InputError(f"{at}: id is missing")
        can_id = _integer(table["id"], f"{at} id", 0, 0x7FF)
        dlc = _integer(table.get("dlc", 8), f"{at} dlc", 0, 8)
        periodic, sporadic = "period_s" in table, "min_interarrival_s" in table
        if periodic == sporadic:
            raise InputError(f"{at}: give period_s (periodic) or min_interarrival_s (sporadic), one of them")
        data = None
        if "data" in table:
            try:
                data = bytes.fromhex(table["data"]) if isinstance(table["data"], str) else None
            except ValueError:
                data = None
            if data is None or len(data) != dlc:
                raise InputError(f"{at} data {table['data']!r}: {dlc} bytes in hexadecimal, e.g. {'00' * dlc!r}")
        if periodic:
            for key in ("min_interarrival_s", "mean_interarrival_s"):
                if key in table:
                    raise InputError(f"{at}: {key} is for a sporadic frame, this one has period_s")
            frame = Frame(fname, can_id, dlc, period_s=_number(table["period_s"], f"{at} period_s", positive=True),
                          offset_s=_number(table.get("offset_s", 0.0), f"{at} offset_s", minimum=0.0),
                          jitter_s=_number(table.get("jitter_s", 0.0), f"{at} jitter_s", minimum=0.0), data=data)
        else:
            if "jitter_s" in table:
                raise InputError(f"{at}: jitter_s is for a periodic frame, this one is sporadic")
            low = _number(table["min_interarrival_s"], f"{at} min_interarrival_s", positive=True)
            mean = _number(table.get("mean_interarrival_s", low), f"{at} mean_interarrival_s", positive=True)
            if mean < low:
                raise InputError(f"{at} mean_interarrival_s {mean!r}: must be >= min_interarrival_s {low!r}")
            frame = Frame(fname, can_id, dlc, offset_s=_number(table.get("offset_s", 0.0), f"{at} offset_s",
                                                               minimum=0.0),
                          min_interarrival_s=low, mean_interarrival_s=mean, data=data)
        add_frame(frame, at)

    loops: list[LoopPlacement] = []
    loop_docs = doc.get("loops", [])
    if not isinstance(loop_docs, list):
        raise InputError(f"{where}: loops must be an array of tables, [[loops]]")
    loop_tasks: list[tuple[Task, str]] = []
    for i, table in enumerate(loop_docs):
        at = f"{where}: loops[{i}]"
        _known(table, _LOOP, at)
        lname = _name(table.get("name"), f"{at} name")
        at = f"{where}: loops[{i}] ({lname})"
        if "." in lname:
            raise InputError(f"{at} name: no '.' in a loop's name (its tasks are named {lname}.sensor, ...)")
        for key in ("file", "measurement_id", "control_id", "sensor", "controller", "actuator"):
            if key not in table:
                raise InputError(f"{at}: {key} is missing")
        if not isinstance(table["file"], str):
            raise InputError(f"{at} file: a loop file's path, e.g. \"../loops/paper.toml\"")
        loop_file = Path(table["file"])
        if not loop_file.is_absolute():
            loop_file = base / loop_file
        from canloop.config.loop import read_loop

        try:
            loop = read_loop(loop_file)
        except InputError as err:
            raise InputError(f"{at} file: {err}") from None
        model = _integer(table.get("model", 2), f"{at} model", 1, 2)
        compensator = table.get("compensator", "none")
        if compensator not in NETWORK_COMPENSATORS:
            raise InputError(f"{at} compensator {compensator!r}: use one of {', '.join(NETWORK_COMPENSATORS)} "
                             "(measured: its delay reports would travel on this bus; the timing is simulated "
                             "before the control, canloop.network.timing)")
        extra = table.get("extra_delay")
        if extra is not None:
            from canloop.config.delays import parse_delay

            if not isinstance(extra, str):
                raise InputError(f"{at} extra_delay: a delay spec string, e.g. \"rd75\"")
            try:
                parse_delay(extra, loop.h)
            except InputError as err:
                raise InputError(f"{at} extra_delay: {err}") from None
        offset = _number(table.get("offset_s", 0.0), f"{at} offset_s", minimum=0.0)
        from canloop.busconf.codec import default_facts

        facts = default_facts()  # the frame lengths: the DBC's facts, without cantools
        meas, ctrl = f"{lname}.Measurement", f"{lname}.Control"
        names = {role: f"{lname}.{role}" for role in ("sensor", "controller", "actuator")}
        add_frame(Frame(meas, _integer(table["measurement_id"], f"{at} measurement_id", 0, 0x7FF),
                        facts.spec("Measurement").dlc, sent_by=names["sensor"]), f"{at} measurement_id")
        add_frame(Frame(ctrl, _integer(table["control_id"], f"{at} control_id", 0, 0x7FF),
                        facts.spec("Control").dlc, sent_by=names["controller"]), f"{at} control_id")
        n_samples = int(math.floor(duration_s / loop.h + 1e-9)) + 1
        for role in ("sensor", "controller", "actuator"):
            rt = _known(table[role], _LOOP_TASK, f"{at} {role}")
            for key in ("node", "exec_s"):
                if key not in rt:
                    raise InputError(f"{at} {role}: {key} is missing")
            task = Task(
                names[role], _name(rt["node"], f"{at} {role}.node"), parse_exec(rt["exec_s"], f"{at} {role}.exec_s"),
                priority=_integer(rt.get("priority", 0), f"{at} {role}.priority"),
                deadline_s=(_number(rt["deadline_s"], f"{at} {role}.deadline_s", positive=True)
                            if "deadline_s" in rt else None),
                period_s=loop.h if role == "sensor" else None,
                offset_s=offset if role == "sensor" else 0.0,
                released_by={"sensor": None, "controller": meas, "actuator": ctrl}[role],
                sends={"sensor": meas, "controller": ctrl, "actuator": None}[role],
                releases=n_samples if role == "sensor" else None,
            )
            loop_tasks.append((task, f"{at} {role}.node"))
        loops.append(LoopPlacement(lname, loop, str(loop_file), model, compensator, names["sensor"],
                                   names["controller"], names["actuator"], meas, ctrl, extra))
        if any(p.name == lname for p in loops[:-1]):
            raise InputError(f"{at}: a loop named {lname!r} exists already")

    task_docs = doc.get("tasks", [])
    if not isinstance(task_docs, list):
        raise InputError(f"{where}: tasks must be an array of tables, [[tasks]]")
    for task, at in loop_tasks:
        add_task(task, at)
    for i, table in enumerate(task_docs):
        at = f"{where}: tasks[{i}]"
        _known(table, _TASK, at)
        tname = _name(table.get("name"), f"{at} name")
        at = f"{where}: tasks[{i}] ({tname})"
        for key in ("node", "exec_s"):
            if key not in table:
                raise InputError(f"{at}: {key} is missing")
        periodic, triggered = "period_s" in table, "released_by" in table
        if periodic == triggered:
            raise InputError(f"{at}: give period_s (periodic) or released_by (a frame's name), one of them")
        if triggered and table["released_by"] not in frames:
            raise InputError(f"{at} released_by: no frame named {table['released_by']!r} "
                             f"(frames: {', '.join(frames) or 'none'})")
        if triggered and "offset_s" in table:
            raise InputError(f"{at}: offset_s is for a periodic task, this one is released by a frame")
        add_task(Task(
            tname, _name(table["node"], f"{at} node"), parse_exec(table["exec_s"], f"{at} exec_s"),
            priority=_integer(table.get("priority", 0), f"{at} priority"),
            deadline_s=(_number(table["deadline_s"], f"{at} deadline_s", positive=True)
                        if "deadline_s" in table else None),
            period_s=_number(table["period_s"], f"{at} period_s", positive=True) if periodic else None,
            offset_s=_number(table.get("offset_s", 0.0), f"{at} offset_s", minimum=0.0),
            released_by=table["released_by"] if triggered else None,
        ), at)
    if not loops and not tasks and not frames:
        raise InputError(f"{where}: nothing on the network (no loops, tasks or frames)")
    return Network(name, bitrate, nodes, tasks, frames, tuple(loops), stuffing, duration_s, seed, description,
                   where)
