"""Recording and replay of palpate sessions as MCAP files (docs/recording.md).

``palpate record`` subscribes to ``palpate/<session>/**`` and writes every
sample it receives, raw, to an MCAP file: one channel per key expression;
``palpate replay`` republishes a recording; the reading API turns one into
numpy arrays.  By concern:

=============  ==============================================================
``schema``     encodings, stream names, the JSON schemas stored in the file
``writer``     :class:`RecordingWriter`: channels, statistics, ``.part`` → file
``recorder``   :func:`~teleop.record.recorder.record`: the Zenoh subscriber
``reader``     :func:`read_recording`: validate and decode to arrays
``adapters``   :func:`joint_log_from_recording` (the offline observers),
               :func:`palpation_records_from_recording` (``palpate identify``)
``replay``     :func:`~teleop.record.replay.replay`: republish over Zenoh
``plots``      the figures of ``palpate plot``
=============  ==============================================================

The command lines are in :mod:`teleop.cli.record` and :mod:`teleop.cli.plot`.
The schema, the writer and the reader use no session, process, control or
Zenoh code (only the wire format :mod:`teleop.transport.protocol`), so a
recording can be read wherever palpate's estimation runs.  This package
re-exports the reading API (and the Zenoh-free writer); import the recorder
and the replay from their modules.
"""

from teleop.record.adapters import RecordedPalpation, joint_log_from_recording, palpation_records_from_recording
from teleop.record.reader import SessionRecording, Stream, read_recording
from teleop.record.schema import binary_schema
from teleop.record.writer import RecordingWriter

__all__ = [
    "RecordedPalpation",
    "RecordingWriter",
    "SessionRecording",
    "Stream",
    "binary_schema",
    "joint_log_from_recording",
    "palpation_records_from_recording",
    "read_recording",
]
