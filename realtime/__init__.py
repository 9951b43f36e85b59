"""The real-process runtime: the clock and sleeps (:mod:`.clock`), the drivers that run the node objects from the
wall clock (:mod:`.drivers`), the plant process, the side channels (:mod:`.loopback`), the recorder, one node
process's main (:mod:`.node_main`), the launcher and the run directory, and the whole loop in one process
(:mod:`.inprocess`).

May import: the root, plant, busconf, recording, nodes, config (the experiment configuration, the delay sequences
and the nodes it builds), never sim, the other runtime.
Imported by: analysis (compare), faults, cli.
"""
