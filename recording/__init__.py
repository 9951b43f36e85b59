"""The recording format: MCAP with JSON-schema channels (frames, per-sample signals, node events), its writer,
its reader (which recovers truncated files) and the virtual-time trace writer (:mod:`.mcapfile`).

May import: the root only. Imported by: sim's callers, realtime (the recorder), analysis, faults, cli.
"""
