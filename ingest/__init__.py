"""Teleoperation logs (MCAP, ROS 1 bag, ROS 2 bag) into tidy trial tables, streaming and
validated; counts read are reconciled with what each container declares.

``preshape ingest PATH... --out DIR`` (:mod:`ingest.cli`) runs :func:`ingest.run.ingest_paths`:

1. :mod:`ingest.detect` finds the logs by magic bytes (files, folders, globs).
2. :mod:`ingest.readers` stream raw messages in file order, in batches (MCAP files and ROS 2
   MCAP storage with our own record walk and salvage; ROS 1 bags through rosbags, or scanned
   record by record when the index is gone; ROS 2 sqlite3 through rosbags);
   :mod:`ingest.typestores` makes the types decodable (the log's definitions, else ROS 2
   Humble and ``datasets/msgs/*.msg``).
3. :mod:`ingest.topicmap` binds topics to logical streams (``ingest/topicmaps/*.toml``).
4. :mod:`ingest.logfile` segments trials by ``/trial/event`` and decodes batches with the numpy
   fast path (:mod:`ingest.fastpath`); :mod:`ingest.quality` flags what looks wrong;
   :mod:`ingest.frames` aligns the streams on the control-frame clock and computes eq. 1.
5. :mod:`ingest.parts` writes each log's tables as it is read; :mod:`ingest.run` skips unchanged
   logs by content hash and assembles ``trials``, ``frames``, ``events``, ``configurations``
   and ``ingest_report`` (schemas of :mod:`preshape.tables`) atomically.

Timestamps: trials, alignment and ``t_ns`` use the container's log time; ``header.stamp`` is
only checked (``stamp_backwards``); MCAP publish time is not used.

Null means "not in the log": master-only logs leave arm, gripper and observation columns null;
a log without a button or toggle stream has ``clutch`` / ``assist_enabled`` False (not
pressed, off; the trial is flagged ``absent:clutch`` / ``absent:assist_enabled``); without an
intention stream ``logged_state`` / ``logged_intention`` are -1 and ``logged_assist_active``
is null. A log without events is one trial whose metadata come from a
sidecar ``<file>.toml`` or a file name ``<subject>-<phase>-<index>``; otherwise its phase, mode
and target are null. ``rate_hz`` is the recorded clock rate (frames - 1 over the span, rounded
to 1 mHz): 450 for the synthetic logs, 100 for the real Geomagic recording.
"""

from __future__ import annotations

from preshape.ingest.errors import IngestError

__all__ = ["IngestError"]
