"""Episode logs in MCAP: JSON-schema channels Foxglove displays, written off the control thread.

- :mod:`minitaur_hil.logs.channels` — topic names and JSON schemas
- :mod:`minitaur_hil.logs.recorder` — :class:`EpisodeRecorder` (bounded queue, writer thread, ``.part`` files),
  :func:`open_recorder`
- :mod:`minitaur_hil.logs.process_recorder` — the same API with the writer in its own process
- :mod:`minitaur_hil.logs.reader` — :func:`read_episode`, :func:`log_files`
- :mod:`minitaur_hil.logs.episodes` — per-episode arrays for rebuilding the replay buffer
- :mod:`minitaur_hil.logs.recover` — salvage a file cut short by a crash
- :mod:`minitaur_hil.logs.export` — CSV per channel, CAN frames as a candump log
"""
