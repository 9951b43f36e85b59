"""The virtual-time runtime: the experiment's configuration (:mod:`.experiment`), the delay sequences
(:mod:`.delays`), the deterministic event loop that drives the node objects over the CAN bus model
(:mod:`.loop`), and the paper's tables (:mod:`.tables`).

May import: the root, plant, busconf, recording, nodes. Imported by: realtime (the configuration and the delay
sequences it shares), analysis, faults, cli.
"""
