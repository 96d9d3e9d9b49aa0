"""MCAP recordings of the bus: record, replay, inspect (and recover), plot; see
docs/recordings.md."""
