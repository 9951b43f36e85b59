"""The three nodes' logic (sensor, controller, actuator), written once and driven by two runtimes.

Each node is a plain object: methods take a time and an input and return what to send or when to act. No
sockets, no sleeps, no globals. The virtual-time runtime (:mod:`canloop.sim`) and the real-process runtime
(:mod:`canloop.nodes.process`) drive the same objects, so their runs compare sample by sample.
"""
