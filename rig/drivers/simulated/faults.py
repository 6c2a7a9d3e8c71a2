"""Planned faults of a simulated camera and the ground truth of what happened to each trigger.

A :class:`FaultPlan` decides per trigger index (:class:`TriggerFaults`) whether the camera misses
the trigger, drops or delays the frame, delivers it incomplete, or loses its link; every decision
is a pure function of the plan's seed and the index, so threads scheduled differently see the
same faults. :class:`SimFrameRecord` and :class:`Fate` are the camera's log of what became of
each trigger (:attr:`rig.drivers.simulated.hardware.SimulatedCamera.log`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from rig.drivers.base import FrameStatus


@dataclass(frozen=True)
class TriggerFaults:
    """What the fault plan does to one trigger."""

    disconnect: bool = False
    missed: bool = False
    dropped: bool = False
    late_s: float = 0.0
    incomplete: bool = False
    incomplete_row_fraction: float = 0.0
    """Where the band of missing rows starts, as a fraction of the image height below the
    top quarter (the test-pattern code stays readable)."""


@dataclass
class FaultPlan:
    """Faults of one simulated camera, keyed by trigger index. ``seed`` fixes the random ones."""

    seed: int = 0
    """Seed of the random faults: the same seed gives the same fault pattern."""
    drop_probability: float = 0.0
    """Chance that a captured frame is lost on the way to the host (its frame id is used up,
    so the drop is a visible gap in device frame ids)."""
    drop_trigger_indices: tuple[int, ...] = ()
    missed_trigger_indices: tuple[int, ...] = ()
    """Triggers the camera does not see at all: no frame and no frame id (only the device
    timestamps show the hole)."""
    late_probability: float = 0.0
    """Chance that a frame reaches the host ``late_delay_s`` late (frames stay in order, so the
    frames behind it queue up)."""
    late_trigger_indices: tuple[int, ...] = ()
    late_delay_s: float = 0.05
    incomplete_probability: float = 0.0
    """Chance of a frame with missing packets: status INCOMPLETE, a band of zero rows."""
    incomplete_trigger_indices: tuple[int, ...] = ()
    disconnect_at_trigger: int | None = None
    """The link drops at this trigger (the first time the camera sees it while acquiring)."""
    disconnect_duration_s: float = 0.5
    """How long the link stays down."""
    reset_frame_ids_on_reconnect: bool = True
    """Whether the frame-id counter restarts at ``frame_id_start`` after a disconnect."""
    clock_drift_ppm: float = 0.0
    """Device clock error: device ns = (1 + drift * 1e-6) * true ns (+ offset)."""
    _blocks: dict[int, np.ndarray] = field(default_factory=dict, init=False, repr=False,
                                           compare=False)

    _BLOCK = 1024

    def _uniforms(self, trigger_index: int) -> np.ndarray:
        b, k = divmod(trigger_index, self._BLOCK)
        block = self._blocks.get(b)
        if block is None:
            # one generator per block of triggers: decisions do not depend on draw order
            block = np.random.default_rng([self.seed, b]).random((self._BLOCK, 4))
            if len(self._blocks) > 8:
                self._blocks.clear()
            self._blocks[b] = block
        return block[k]

    def decisions(self, trigger_index: int) -> TriggerFaults:
        """The faults planned for ``trigger_index`` (pure: same plan, same answer)."""
        i = int(trigger_index)
        u_drop, u_late, u_incomplete, u_row = self._uniforms(i)
        late = i in self.late_trigger_indices or u_late < self.late_probability
        incomplete = (i in self.incomplete_trigger_indices
                      or u_incomplete < self.incomplete_probability)
        return TriggerFaults(
            disconnect=i == self.disconnect_at_trigger,
            missed=i in self.missed_trigger_indices,
            dropped=i in self.drop_trigger_indices or u_drop < self.drop_probability,
            late_s=self.late_delay_s if late else 0.0,
            incomplete=incomplete, incomplete_row_fraction=float(u_row) if incomplete else 0.0)


class Fate(enum.StrEnum):
    """What happened to one trigger at one camera (ground truth)."""

    DELIVERED = "delivered"
    DROPPED = "dropped"                 # captured, id used, lost in transfer
    MISSED = "missed"                   # trigger not seen: no frame, no id
    OVERFLOW = "overflow"               # captured, id used, device buffer full
    DISCONNECTED = "disconnected"       # link down (or not re-opened yet): no frame, no id
    LOST_IN_DISCONNECT = "lost-in-disconnect"  # captured, still on the device when the link fell


@dataclass
class SimFrameRecord:
    """Ground truth for one trigger seen by one camera."""

    trigger_index: int
    trigger_host_ns: int
    """True (host monotonic) time of the trigger edge."""
    fate: Fate
    device_frame_id: int | None = None
    device_timestamp_ns: int | None = None
    status: FrameStatus | None = None
    delivery_host_ns: int | None = None
    """When the frame reaches the host (DELIVERED only)."""


__all__ = ["Fate", "FaultPlan", "SimFrameRecord", "TriggerFaults"]
