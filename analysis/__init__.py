"""Analysis of what a loop did: replay of a recording (:mod:`.replay`), emulation against simulation
(:mod:`.compare`), the paper's figures (:mod:`.figures`) and a sweep's summary and figures (:mod:`.sweep_summary`,
:mod:`.sweep_plots`). The diagnosis of measured data has a room of its own, :mod:`canloop.diagnosis`.

May import: the root, plant, busconf, recording, nodes, sim, realtime (compare's drivers). Not diagnosis (same
rank). Imported by: faults, cli.
"""
