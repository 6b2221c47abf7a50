"""`asmq replay`: MCAP recordings -> a Rerun recording (.rrd) with a blueprint; the same
logging serves the live view (`asmq watch --viewer / --rrd`).

Reads each run's recording (every segment of it: given `RUN.mcap`, also `RUN.part1.mcap`,
...; a later segment supersedes an earlier one from its `start_seq` on, the rule of
`services.recording.segments`; a truncated file is read up to the truncation) and writes one
Rerun recording holding every run given, each under its own entity tree, with a blueprint
stored in the file so that the viewer opens on a view made for "how did this policy form?".

The modules, one concept each:
  layout     timelines, entity names, series, colours, run labels (the recording's shape)
  source     reading a run: effective blocks with their eval columns, an episode range
  choice     which episodes get per-step rows (--steps)
  columns    `send_columns` columns from numpy, through the archetypes' public `.columns()`
  rows       consecutive blocks as per-step columns with their timelines
  steps      per-step panels: the action values (Q, T1, T2, Π*, a), E, flags, set sizes
  maps       the field map: each episode's path, visits and sprays, the fields finished
  policy     the policy-formation panel: greedy episodes' paths side by side
  episodes   the per-episode curves
  styles     what is logged once per run (names, colours, the map, the panels' axes)
  runlog     RunLog: one run, block by block (the one logging path)
  blueprint  the layout the viewer opens on
  write      recordings -> a recording stream or an .rrd file
  serve      the native viewer, the web viewer on 127.0.0.1
  cli        the `asmq replay` command
  live       `asmq watch --viewer / --rrd`: the same logging over Zenoh

`rerun FILE.mcap` is Rerun's own MCAP import (the raw messages): Rerun 0.41 runs no
external importer (`rerun-importer-*`) for a file type it imports itself.

Import from the modules themselves (this package imports none of them, so loading one does
not load the rest).
"""
