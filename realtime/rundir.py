"""The run directory: how the launcher and the node processes of one run find each other (files only).

::

    runs/<stamp>-m<model>-<delay>-s<seed>/
        config.json        written by the launcher before it starts anything: the experiment, the speed, the bus,
                           the recording's path, real-time options, the launcher's pid
        ready/<node>.json  written by each node once it is set up (bus open, sockets connected, warmed up):
                           its pid and its real-time report (scheduler, affinity, gc.freeze, ...)
        start.json         written by the launcher when every node is ready: t0 (CLOCK_MONOTONIC ns, a little
                           in the future), the matching wall-clock instant, every node's pid
        <node>.log         the node's stdout and stderr
        plant.sock, recorder.sock   the loopback side channels (:mod:`.loopback`)
        canloop.pid        the launcher's pid and the nodes' process group, while the run is up (scripts/down.sh)
        result.json        the launcher's summary when the run is over

Every JSON file is written atomically (temporary file, then rename), so a reader sees it whole or not at all. Every
file of the run directory (JSON files, logs, the recording) has mode 0666 minus the umask: 0644 under the usual
umask 022 (:mod:`canloop.files`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

NODES = ("plant", "recorder", "sensor", "controller", "actuator")
LOOP_NODES = ("sensor", "controller", "actuator")


def write_json(path: Path, data: Any) -> None:
    """``data`` as JSON at ``path``, atomically, mode 0666 minus the umask (:mod:`canloop.files`)."""
    from canloop.files import write_atomically

    write_atomically(path, lambda fh: json.dump(data, fh, indent=1, sort_keys=True))


def read_json(path: Path) -> Any:
    with open(path) as fh:
        return json.load(fh)


class RunDir:
    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def start_path(self) -> Path:
        return self.path / "start.json"

    @property
    def pid_path(self) -> Path:
        return self.path / "canloop.pid"

    @property
    def result_path(self) -> Path:
        return self.path / "result.json"

    def ready_path(self, node: str) -> Path:
        return self.path / "ready" / f"{node}.json"

    def log_path(self, node: str) -> Path:
        return self.path / f"{node}.log"

    def config(self) -> dict[str, Any]:
        return read_json(self.config_path)

    def mark_ready(self, node: str, info: dict[str, Any]) -> None:
        self.ready_path(node).parent.mkdir(exist_ok=True)
        write_json(self.ready_path(node), info)

    def ready(self) -> dict[str, dict[str, Any]]:
        out = {}
        for node in NODES:
            try:
                out[node] = read_json(self.ready_path(node))
            except FileNotFoundError:
                pass
        return out

    def wait_start(self, should_stop=None, timeout_s: float = 120.0, poll_s: float = 0.002) -> dict[str, Any]:
        """Block until the launcher has written start.json; raises TimeoutError (or returns {} when stopped)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return read_json(self.start_path)
            except FileNotFoundError:
                pass
            if should_stop is not None and should_stop():
                return {}
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.start_path} not written within {timeout_s:g} s")
            time.sleep(poll_s)
