"""canloop: distributed adaptive control over CAN, after the seed paper
"Fractional Dead-time Modeling for Variable Sampling to Actuation Delay Compensation in Distributed Real-Time
Control Systems".

Import namespace (one distribution, one namespace; the design card's folders are mapped into it):

- ``canloop.plant``    (folder ``plant/``): the plant of eq. 1, its discretisation (eqs. 7-19), exact integration.
- ``canloop.nodes``    (folder ``nodes/``): sensor, controller (RLS + pole placement) and actuator logic, written
  once, free of sockets and sleeps; plus the real-process runtime that drives them from the wall clock.
- ``canloop.busconf``  (folder ``busconf/``): the DBC, the bus configuration and the frame codec.
- ``canloop.analysis`` (folder ``analysis/``): replay, compare and diagnose.
- ``canloop``          (folder ``canloop/``): the paper's constants, delay sequences, the CAN timing model, the
  virtual-time runtime, experiments and the command line.
"""

__version__ = "0.1.0"
