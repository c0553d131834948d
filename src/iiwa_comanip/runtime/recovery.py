"""Operator Reset after a fault: the drives' CiA 402 fault reset is part of it.

A latched fault stopped the platform (e-stop profile, the drives quick-stopped). A Reset from the
operator may only bring the controller back to IDLE once nothing would latch a fault again, and the
drives must be driveable then. The drives' own faults are latched in the master until it sends them
a fault reset, so the Reset cannot wait for them to clear by themselves. :class:`ResetSequence`
runs the Reset over the next control cycles, never blocking the loop::

    Reset ──► drives.fault_reset()                 (master's latched faults cleared, 0x80 pulsed)
          ──► wait: drives.fault_reset_done        (every drive out of FAULT, or the grace is over)
              and the supervisor objects to nothing (the cycle's ``Controller.condition``)
          ──► drives.begin_enable()                (walk to OPERATION ENABLED, zero velocity)
          ──► wait: DriveFeedback.enabled
          ──► Controller.reset()                   (FAULT -> IDLE)

Any objection on the way ends the Reset as refused, with the objection as the reason, the drives
quick-stopped again and the fault still latched: a persistent drive fault (the drive stays in FAULT,
or repeats its EMCY) or any other cause that is still there. The whole sequence is bounded by
``timeout_s`` of loop time (default: ``drives.recovery_timeout_s`` + 1 s). A non-drive cause that is
present when the Reset arrives refuses it at once, as before.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

from iiwa_comanip.runtime.controller import Controller, ControllerState
from iiwa_comanip.runtime.supervisor import FaultCode

log = logging.getLogger(__name__)

#: the supervisor's rules the drives' fault reset can clear (checked again once it had its effect)
DRIVE_CODES = frozenset({FaultCode.DRIVE_FAULT, FaultCode.CAN_ERROR})


class ResettableDrives(Protocol):
    """What the sequence needs of :class:`~iiwa_comanip.hw.drives.WheelDrives`."""

    @property
    def fault_reset_done(self) -> bool: ...

    @property
    def recovery_timeout_s(self) -> float: ...

    def fault_reset(self) -> None: ...

    def begin_enable(self, timeout_s: float | None = None) -> None: ...

    def quick_stop(self) -> None: ...


class ResetSequence:
    """One operator Reset in progress (see the module docstring); :meth:`step` once per cycle."""

    def __init__(self, drives: ResettableDrives, controller: Controller, t_s: float, *,
                 cmd_id: int = 0, timeout_s: float | None = None) -> None:
        self.drives = drives
        self.controller = controller
        self.cmd_id = cmd_id
        # default: what the drives may take (grace + walk), plus a second of loop time
        self.deadline_s = t_s + (timeout_s if timeout_s is not None else drives.recovery_timeout_s + 1.0)
        self.phase = "fault_reset"
        drives.fault_reset()
        log.info("reset: fault reset sent to the drives")

    def step(self, t_s: float, drives_enabled: bool) -> dict[str, Any] | None:
        """Advance after this cycle's ``Controller.step``; the command result once finished, else None."""
        ctl = self.controller
        if ctl.state is not ControllerState.FAULT:
            return self._finish(True, "no fault to reset")
        cond = ctl.condition
        if self.phase == "fault_reset":
            if cond is not None and cond.code not in DRIVE_CODES:
                return self._refuse(f"fault condition still present: {cond.code.value}: {cond.message}")
            if not self.drives.fault_reset_done:
                return self._timeout(t_s)
            if cond is not None:
                return self._refuse(f"fault condition still present: {cond.code.value}: {cond.message}")
            self.drives.begin_enable()
            self.phase = "enabling"
            return None
        if cond is not None:
            return self._refuse(f"fault condition still present: {cond.code.value}: {cond.message}")
        if not drives_enabled:
            return self._timeout(t_s)
        ctl.reset()
        res = ctl.last_command_result or {}
        if ctl.state is ControllerState.IDLE:
            return self._finish(True, str(res.get("reason", "fault reset")))
        return self._refuse(str(res.get("reason", "refused by the controller")))

    def abort(self, reason: str) -> dict[str, Any]:
        """End the sequence from outside (Cancel, an exception in the cycle): refused, drives stopped."""
        return self._refuse(reason)

    # ------------------------------------------------------------------ internals
    def _timeout(self, t_s: float) -> dict[str, Any] | None:
        if t_s > self.deadline_s:
            return self._refuse(f"reset timed out in phase {self.phase}")
        return None

    def _refuse(self, reason: str) -> dict[str, Any]:
        self.drives.quick_stop()
        log.warning("reset refused: %s", reason)
        return self._finish(False, reason)

    def _finish(self, accepted: bool, reason: str) -> dict[str, Any]:
        self.phase = "done"
        res = {"kind": "reset", "accepted": accepted, "reason": reason, "id": self.cmd_id}
        self.controller.last_command_result = {k: v for k, v in res.items() if k != "id"}
        return res
