"""The virtual-time runtime: the deterministic event loop that drives the node objects over the CAN bus model
(:mod:`.loop`), the paper's tables (:mod:`.tables`), sweeps (:mod:`.sweep`, :mod:`.engine`) and the analytic
cost (:mod:`.cost`). Its configuration comes from :mod:`canloop.config`.

May import: the root, plant, busconf, recording, nodes, config. Imported by: analysis, faults, cli (not by
realtime, the other runtime of the same rank).
"""
