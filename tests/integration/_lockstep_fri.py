"""The lock-step rig (``_lockstep``) with the arms over KUKA FRI: the daemon's Runtime polls a real
:class:`~iiwa_comanip.hw.fri_link.FriLink` (its responder process answering on loopback) while both Sunrise
controllers are played by the emulator (:class:`~iiwa_comanip.sim.fri_robot.FriRobot`) from the rig's
simulated arms, one monitoring message per arm and cycle.

Each cycle: the robots send (barrier A: the responder has read every datagram of the cycle, garbage
included), their answers are back at the robots (barrier A': the emulator's quality sees every answer),
then the Runtime's cycle and the drive barriers of ``_lockstep``. Sample ages are counted in simulated
time (:class:`SimTimeFriLink`: a sample is as old as the simulated time since the poll that first saw
it), so ``ARM_STALE`` follows the cycles, not this machine's speed. The emulator judges answers on wall
time against a deadline stretched far beyond any barrier: only a missing answer lowers its quality.
"""

from __future__ import annotations

import math
import time
from typing import Any

from iiwa_comanip.hw.fri import Quality, SessionState
from iiwa_comanip.hw.fri_link import FriArmConfig, FriLink, torque_sources
from iiwa_comanip.runtime.supervisor import fri_start_refusal
from iiwa_comanip.sim.fri_robot import Endpoint, FriRobot, FriRobotParams

from _lockstep import BARRIER_S, LockstepRig

#: a garbage datagram the robot host sends (a protobuf header field cut short): malformed, ``bad_encoding``
GARBAGE = b"\x0a\x05\x08"


class SimTimeFriLink(FriLink):
    """A :class:`FriLink` whose :meth:`age_s` counts simulated time: since the poll that first saw the sample."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._first_seen: dict[str, tuple[int, float]] = {}

    def poll(self, now_s: float) -> int:
        n = super().poll(now_s)
        for arm in self.arms:
            s = self.latest(arm)
            if s is not None and self._first_seen.get(arm, (None, 0.0))[0] != s.seq:
                self._first_seen[arm] = (s.seq, now_s)
        return n

    def age_s(self, arm: str, now_s: float) -> float:
        seen = self._first_seen.get(arm)
        return now_s - seen[1] if seen is not None else math.inf

    def total(self, name: str) -> int:
        """One counter of the responder, both arms, read now (:meth:`FriLink.peek_counters`)."""
        return sum(getattr(self.peek_counters(a), name) for a in self.arms)


class FriLockstepRig(LockstepRig):
    """See the module docstring; ``robot``: the emulator (``robot.controllers[arm].inject(kind)``)."""

    def __init__(self, config: Any, **kwargs: Any) -> None:
        super().__init__(config, **kwargs)          # the drives come up; its UDP arm link is replaced below
        self.sender.close()
        self.link.close()
        arms = self.ctl.arms
        f = config.arm_link.fri
        sources = torque_sources(self.model, self.ctl.tools, arms, torque=f.torque,
                                 measured_sign=f.measured_torque_sign, sunrise_load=f.sunrise_load)
        self.link = SimTimeFriLink([FriArmConfig(a, "127.0.0.1", 0, "127.0.0.1") for a in arms], sources=sources,
                                   max_age_s=config.safety.arm_sample_max_age_s,
                                   malformed_streak=f.malformed_streak, start_timeout_s=BARRIER_S * 6)
        self.hw.arm_link = self.link
        self.hw.inputs.pop("arm_link", None)
        self.hw.inputs.update(self.link.inputs())
        params = FriRobotParams(sunrise_load=f.sunrise_load, answer_deadline_ms=BARRIER_S * 10e3,
                                quality_window_s=BARRIER_S * 100)
        self.robot = FriRobot(self.arms, self.model,
                              [Endpoint(a, "127.0.0.1", "127.0.0.1", self.link.ports[a]) for a in arms], params)
        self.answer_timeouts = 0
        self.datagrams_sent = 0          #: to the link since it opened (monitoring messages and garbage): barrier A
        assert self.run_until(lambda: self.sessions_in(SessionState.COMMANDING_ACTIVE), 10.0), self.sessions()

    # ------------------------------------------------------------------ the robots' side of one cycle
    def _feed_arms(self, t: float) -> None:
        robot = self.robot
        robot.arms = self.arms
        robot.push = tuple(self.wrench)
        sent0 = sum(c.sent_messages for c in robot.controllers.values())
        if self.arm_link_enabled:
            robot.tick()
        self.datagrams_sent += sum(c.sent_messages for c in robot.controllers.values()) - sent0
        deadline = time.monotonic() + BARRIER_S
        while self.link.total("received") < self.datagrams_sent:       # barrier A
            if time.monotonic() > deadline:
                self.barrier_timeouts += 1
                break
            time.sleep(0.0002)
        answered = self.link.total("answered")
        deadline = time.monotonic() + BARRIER_S
        while sum(c.commands for c in robot.controllers.values()) < answered:   # barrier A'
            if time.monotonic() > deadline:
                self.answer_timeouts += 1
                break
            robot.receive(0.005)

    def send_garbage(self, arm: str, n: int = 1) -> None:
        """``n`` malformed datagrams from ``arm``'s robot host (its own socket): counted by barrier A."""
        for _ in range(n):
            self.robot.socks[arm].sendto(GARBAGE, ("127.0.0.1", self.link.ports[arm]))
        self.datagrams_sent += n

    # ------------------------------------------------------------------ what the daemon sees
    def sessions(self) -> dict[str, Any]:
        return {a: (s.session_state, s.quality, s.safety_state) for a, s in self.link.session_status().items()}

    def sessions_in(self, *states: SessionState) -> bool:
        st = self.link.session_status()
        return all(s.session_state in states and s.quality is not None and s.quality >= Quality.GOOD
                   for s in st.values()) and len(st) == len(self.ctl.arms)

    def start_allowed(self) -> bool:
        return fri_start_refusal(self.link.session_status(), self.ctl.arms) is None

    def close(self) -> None:
        try:
            self.robot.close()
        finally:
            super().close()
