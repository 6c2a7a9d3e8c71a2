"""Synchronized recording (docs/recording.md): the recorder, its ring buffers, writers,
trigger-index matching, live status, diagnostics and the driver factory."""

from capture.record.recorder import RecordConfig, Recorder, RecordResult
from capture.record.softtrigger import HostTrigger

__all__ = ["HostTrigger", "RecordConfig", "RecordResult", "Recorder"]
