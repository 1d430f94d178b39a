"""Recordings in the formats of the field: MCAP files with JSON messages and JSON schemas.

- :mod:`.schemas`: a JSON schema per topic, generated from :data:`services.common.schema.FIELDS`
  (units, ranges and descriptions included), so Foxglove and Lichtblick open a file with no plugin;
- :mod:`.mcapfile`: the MCAP writer (periodically flushed chunks, so a killed writer loses little),
  the reader (sensor log for `vdse replay`), the recovery of a truncated file;
- :mod:`.bus`: the recorder that attaches to a running deployment (`vdse record`, `vdse run --mcap`).

The `mcap` package is an optional extra (``pip install -e '.[mcap]'``); :func:`.mcapfile.require_mcap`
says so when it is missing. This package imports nothing of Zenoh unless :mod:`.bus` is imported.
"""
