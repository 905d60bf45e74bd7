"""Our MCAP trial profile (docs/data-contract.md §2), layered one way (docs/architecture.md §2):

- top: `trial_io` — a `Trial` → one MCAP (`write_trial`), our MCAP → a `Recording`
  (`read_recording`);
- middle: `writer` (the profile's chunked writer), `reader` (the CRC-validating record scan),
  `check` (integrity of any MCAP), `readback` (a trial as its file reads back, in memory);
- bottom: `profile` — schemas, channel layout, message encoders and decoders, `SourceChunks`.
"""
