"""Analysis of what a loop did: replay of a recording (:mod:`.replay`), emulation against simulation
(:mod:`.compare`), the diagnosis of what the nominal model gets wrong (:mod:`.diagnose` and its parts), the
identification maths it shares (:mod:`.ident`), and the paper's figures (:mod:`.figures`).

May import: the root, plant, busconf, recording, nodes, sim, realtime (compare's drivers). Imported by: faults,
cli.
"""
