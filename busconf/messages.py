"""What the nodes say to each other, independent of how it is carried (CAN frame or virtual-bus event).

These are the decoded contents of the DBC messages in busconf/canloop.dbc (``Measurement``, ``Control``,
``Actuated`` and the four ``<Node>Heartbeat`` messages); encoding to bytes (with the sequence counter and end-to-end protection) is the codec's job
(:mod:`canloop.busconf.codec`), not the nodes'. They live in the bus room so that the codec needs no node code;
the nodes (:mod:`canloop.nodes`) import them from here.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Measurement:
    """Sensor -> controller: sample k, taken at the sampling instant t_k = t0 + k h."""

    k: int
    y: float


@dataclass(frozen=True, slots=True)
class Control:
    """Controller -> actuator: u(k), to be applied at t_k + tau_k."""

    k: int
    u: float


@dataclass(frozen=True, slots=True)
class Actuated:
    """Actuator -> controller: u(k) was written to the plant at t_k + delay_s (the measured-delay compensator,
    :mod:`canloop.nodes.compensation`; the acknowledgements of issue 9, :mod:`canloop.nodes.controller`). The
    instant is on the time base the nodes share (t_k = t0 + k h)."""

    k: int
    delay_s: float
    written: int = 0  # bit i set: u(k-1-i) was written too (i < WRITTEN_BITS), so one lost report is made good


@dataclass(frozen=True, slots=True)
class Substitute:
    """Controller -> actuator, after Control(k, u): the value to write if the control stream stops (the watchdog's
    ``substitute`` action, :class:`canloop.nodes.actuator.WatchdogSettings`): u = r(k) A(1) / B(1) under the
    controller's estimate, the input that holds the output at the reference (issue 9); ``u_next`` = u(k+1|k), the
    controller's control law on its model's prediction of y(k+1), which the actuator writes if Control(k+1) is
    missed."""

    k: int
    u: float
    u_next: float


#: |u| and |u_next| a ``Substitute`` frame carries (its 16-bit signals at 0.001 per bit, the DBC's range); the
#: controller clips to it: a fallback value beyond it is no fallback
SUBSTITUTE_LIMIT = 32.767


#: samples before k an ``Actuated`` frame reports on (its 4-bit ``written`` signal)
WRITTEN_BITS = 4


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """CANopen-like heartbeat of one node (DBC ``<node>Heartbeat``, 0x700 + node id).

    ``node`` is the DBC node name (Sensor, Controller, Actuator, Monitor), ``state`` a name of the DBC value table
    (BootUp, Operational, Stopped, PreOperational), ``count`` the heartbeat's index j on the node's schedule
    (:mod:`canloop.nodes.heartbeat`), ``rejected`` the frames the node has rejected so far.
    """

    node: str
    state: str
    count: int
    rejected: int = 0
