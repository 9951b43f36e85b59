"""Faults: the campaign that injects them and scores the loop (:mod:`.campaign`), and the intruder process that
floods, forges and replays frames on a live bus (:mod:`.intruder`).

May import: everything below it (root, plant, busconf, recording, nodes, sim, realtime, analysis). Imported by:
cli.
"""
