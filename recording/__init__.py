"""The one record interface every producer and backend of a run's records shares (:mod:`.sink`: ``RecordSink``);
the recording format: MCAP with JSON-schema channels (frames, per-sample signals, node events), its writer,
its reader (which recovers truncated files) and the virtual-time trace writer (:mod:`.mcapfile`); the same
channels served live over Foxglove's WebSocket protocol (:mod:`.live`, foxglove-sdk); the Foxglove layout that
shows them (:mod:`.foxglove_layout`).

May import: the root only. Imported by: sim's callers, realtime (the drivers' record sink, the recorder),
analysis, faults, cli.
"""
