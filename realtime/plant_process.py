"""The plant process: the plant of eq. 1 integrated exactly between input changes, in soft real time.

The plant answers two kinds of requests over its loopback I/O channel (:mod:`canloop.realtime.loopback`),
each stamped by the requesting node with the experiment time it happened at (the shared CLOCK_MONOTONIC base,
:mod:`canloop.realtime.clock`):

- the sensor's read at its actual sampling instant t_k: the answer is y(t_k), exactly;
- the actuator's write of u at its actual actuation instant t_act: u holds from t_act on (zero-order hold).

So the plant's own scheduling latency never enters the physics: what it computes is the output of eq. 1 at the
instants the nodes acted, as if the plant were continuous hardware. :class:`PlantState` keeps the main
integrator (:class:`~canloop.plant.integrator.PlantIntegrator`) at the last input change and answers reads from
a probe copy advanced to the read instant, so reads never move the trajectory and a write always integrates
exactly from the previous one.

Ordering. Requests from the two nodes come over two connections; when a write for an instant before an
already-answered read arrives (the actuator's message overtaken by the sensor's, both within a few tens of
microseconds), the trajectory from then on is still exact, but the read already answered did not see that input
change: it is counted (``read_before_input``, with the lag). A read for an instant before the last write is
answered from the state before that write when it lies in between (exact), otherwise clamped and counted
(``read_reordered``).

The true-plant effects of :mod:`canloop.plant.effects` (gain, saturation, deadzone, sensor bias, noise,
quantisation, a load step) are applied here exactly as :func:`canloop.sim.loop.simulate` applies them (``canloop run
--gain-ratio``, ``--sensor-bias``, ``--actuator-limit``, ``--noise``); frame loss is a bus fault, not a plant
effect: the receiving nodes drop the lost frames (``--loss``, :mod:`canloop.realtime.drivers`).
"""

from __future__ import annotations

import copy
from collections import Counter

from canloop.plant.effects import PlantEffects
from canloop.plant.integrator import PlantIntegrator
from canloop.plant.model import ContinuousPlant
from canloop.realtime.warmup import REHEARSAL_RECEIVE_SLACK_WALL_S, rehearsal_wait_s


class PlantState:
    """The plant side of the loop for the wall-clock runtimes (the plant process and the in-process runtime)."""

    def __init__(self, plant: ContinuousPlant, effects: PlantEffects | None = None, n_samples: int = 0):
        self.effects = effects or PlantEffects()
        fx = self.effects
        # the same draws as canloop.sim.loop.simulate (PlantEffects.draws; its lost updates are the bus's here)
        self._noise = fx.draws(n_samples)[0]
        self.main = PlantIntegrator(plant)
        self._before = copy.deepcopy(self.main)  # the state before the last input change
        self._probe = copy.deepcopy(self.main)
        self._load_applied = fx.load_step_time_s is None
        self.u_command = 0.0  # the actuator's last command (before effects)
        self.last_read_t = float("-inf")
        self.reads = 0
        self.writes = 0
        self.events: Counter[str] = Counter()
        self.max_read_before_input_s = 0.0

    def _apply_load_until(self, t: float) -> None:
        fx = self.effects
        if not self._load_applied and t >= fx.load_step_time_s:
            self._change_input(fx.load_step_time_s, fx.actuate(self.u_command) + fx.load(fx.load_step_time_s))
            self._load_applied = True

    def _change_input(self, t: float, plant_input: float) -> None:
        self._before = copy.deepcopy(self.main)
        self.main.apply_at(t, plant_input)
        self._probe = copy.deepcopy(self.main)

    def read(self, k: int, t: float) -> tuple[float, float]:
        """(y as the sensor reads it, true y) at experiment time t (the sampling instant of sample k)."""
        self.reads += 1
        self._apply_load_until(t)
        if t >= self._probe.t:
            probe = self._probe
        elif t >= self.main.t:
            probe = self._probe = copy.deepcopy(self.main)
        elif t >= self._before.t:
            probe = copy.deepcopy(self._before)
        else:
            self.events["read_reordered"] += 1
            t, probe = self.main.t, copy.deepcopy(self.main)
        probe.advance_to(t)
        self.last_read_t = max(self.last_read_t, t)
        y_true = probe.output()
        noise = float(self._noise[k]) if 0 <= k < self._noise.size else 0.0
        return self.effects.measure(y_true, noise), y_true

    def write(self, k: int, t: float, u: float) -> None:
        """The actuator writes u at experiment time t: held from t on."""
        self.writes += 1
        self._apply_load_until(t)
        if t < self.main.t:  # cannot happen with one actuator (its writes are in time order); never go backwards
            self.events["write_reordered"] += 1
            t = self.main.t
        if t < self.last_read_t:
            self.events["read_before_input"] += 1
            self.max_read_before_input_s = max(self.max_read_before_input_s, self.last_read_t - t)
        self.u_command = float(u)
        fx = self.effects
        self._change_input(t, fx.actuate(u) + fx.load(t))

    def summary(self) -> dict:
        return {
            "reads": self.reads,
            "writes": self.writes,
            "events": dict(self.events),
            "max_read_before_input_s": self.max_read_before_input_s,
            "t_s": self.main.t,
        }


class PlantRehearsal:
    """The plant's side of the rehearsal before each sample (:class:`canloop.realtime.warmup.Rehearsal`): a twin
    :class:`PlantState`, fed the very requests the plant handled, one sample behind, answers them again just before
    the next sampling instant (its replies encoded, not sent), so that the sensor's read finds the plant's read path
    in the caches. The plant's own state is never touched; a twin that raises is dropped (``failed``)."""

    def __init__(self, plant: ContinuousPlant, effects: PlantEffects | None, n_samples: int, h: float, clock):
        self.twin = PlantState(plant, effects, n_samples)
        self.h = float(h)
        self.clock = clock
        self.requests: list[tuple[float, bool, int, float]] = []  # (t, is_read, k, u) handled since the last one
        self.next_k = 0  # the sample whose read comes next
        self.rehearsals = 0
        self.failed: str | None = None

    def note(self, t: float, is_read: bool, k: int, u: float) -> None:
        self.requests.append((t, is_read, k, u))
        if is_read:
            self.next_k = max(self.next_k, k + 1)

    def wait_s(self) -> float | None:
        """Wall seconds until the rehearsal before the next read (<= 0: now), None when there is none to make
        (the rules of :meth:`canloop.realtime.drivers._Driver.rehearsal_wait`)."""
        if not self.requests or self.failed is not None:
            return None
        # its wait is a poll, which overshoots as a receive does: the same slack
        wait = rehearsal_wait_s(self.clock.wall_seconds_until(self.next_k * self.h), self.h / self.clock.speed,
                                REHEARSAL_RECEIVE_SLACK_WALL_S)
        if wait is None:
            self.requests.clear()
        return wait

    def rehearse(self) -> None:
        from canloop.realtime.loopback import encode_plant_reply

        requests, self.requests = self.requests, []
        if self.failed is not None or not requests:
            return
        try:
            for t, is_read, k, u in requests:
                if is_read:
                    encode_plant_reply(*self.twin.read(k, t))
                else:
                    self.twin.write(k, t, u)
        except Exception as err:  # never the plant's business: it runs on without the twin
            self.failed = f"{type(err).__name__}: {err}"
            return
        self.rehearsals += 1

    def report(self) -> dict:
        return {"rehearsals": self.rehearsals, "failed": self.failed}


def serve(state: PlantState, server, should_stop, on_event=None, poll_s: float = 0.05,
          rehearsal: PlantRehearsal | None = None) -> None:
    """The plant process's loop: answer reads and take writes from :class:`MessageServer` ``server`` until
    ``should_stop()``. Messages that arrived together are handled in the order of their instants. With a
    ``rehearsal``, the requests are run again on its twin before each sampling instant."""
    from canloop.realtime.loopback import decode_plant_request, encode_plant_reply

    while not should_stop():
        wait = poll_s
        if rehearsal is not None:
            due = rehearsal.wait_s()
            if due is not None and due <= 0:
                rehearsal.rehearse()
                continue
            if due is not None:
                wait = min(wait, due)
        batch = []
        for conn, data in server.poll(wait):
            try:
                op, k, t, u = decode_plant_request(data)
            except ValueError as err:
                if on_event is not None:
                    on_event("rejected", None, {"reason": "bad_plant_request", "detail": str(err)})
                continue
            batch.append((t, op == "R", k, u, conn))
        batch.sort(key=lambda item: (item[0], item[1]))  # at equal instants the write goes first
        for t, is_read, k, u, conn in batch:
            if rehearsal is not None:
                rehearsal.note(t, is_read, k, u)
            if is_read:
                y, y_true = state.read(k, t)
                try:
                    conn.sendall(encode_plant_reply(y, y_true))
                except OSError:
                    pass  # the sensor went away; the launcher reports it
            else:
                before = state.events["read_before_input"]
                state.write(k, t, u)
                if on_event is not None and state.events["read_before_input"] > before:
                    on_event("read_before_input", t, {"k": k, "lag_s": state.last_read_t - t})
