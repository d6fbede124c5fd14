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

import importlib

#: the re-exported names and their modules, imported on first use (``palpate record`` needs neither the
#: adapters nor the identification code they pull in: scipy alone takes 0.45 s to import)
_EXPORTS = {
    "RecordedPalpation": "teleop.record.adapters",
    "joint_log_from_recording": "teleop.record.adapters",
    "palpation_records_from_recording": "teleop.record.adapters",
    "SessionRecording": "teleop.record.reader",
    "Stream": "teleop.record.reader",
    "read_recording": "teleop.record.reader",
    "binary_schema": "teleop.record.schema",
    "RecordingWriter": "teleop.record.writer",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'teleop.record' has no attribute {name!r}")
    value = globals()[name] = getattr(importlib.import_module(module), name)
    return value
