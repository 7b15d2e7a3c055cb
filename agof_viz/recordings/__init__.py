"""Recordings: everything about a session on disk, one role per module.

- :mod:`.format`: a session's files, names and headers (``docs/recording-format.md``);
- :mod:`.raw`: raw sample files — the project's v1 CSV (reader and plain writer), BROAD trials, Fusion's
  CSV, the dfjimu rig recordings;
- :mod:`.writer`: :class:`~.writer.SessionWriter`, a session written as it happens;
- :mod:`.reader`: :func:`~.reader.load_session`, a session loaded back exactly;
- :mod:`.live_recorder`: :class:`~.live_recorder.LiveRecorder`, the pipeline's session of a live run;
- :mod:`.player`: :class:`~.player.SessionPlayer`, a recording on a timeline;
- :mod:`.command`: ``python -m agof_viz.recordings``, a session recorded without the viewer.

(A recording streamed like a board is a source: :class:`agof_viz.sources.paced.ReplaySource`.) This file
imports nothing, so the sources can read raw files without loading the rest.
"""
