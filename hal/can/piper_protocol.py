"""The AgileX PiPER arm's own CAN protocol (frames in :mod:`hal.can.piper`).

The PiPER's controller takes joint POSITION targets; this protocol serves the velocity
interface by integrating the velocity command into a target one period ahead of the
target it sent before (started from the measured position when the arm is enabled, and
kept within ``max_lead`` [rad] (+ 3 periods at speed) of the measured position so that a blocked joint cannot
wind up a far target).  Each cycle sends the targets 0x155..0x157 then the mode frame
0x151 (CAN command mode, MOVE J, position-velocity); feedback 0x2A5..0x2A7 (positions),
0x251..0x256 (velocities), 0x261..0x266 (driver enabled), 0x2A1 (status: the liveness
signal and the faults).  Bring-up: mode frame, joint limits 0x474, wait for feedback.
Quick stop = 0x150 emergency stop; reset = 0x150 resume.
"""

from __future__ import annotations

import can
import numpy as np

from hal.can import piper as pp
from hal.can.protocol import (
    BadFrame,
    BringUpError,
    CanLink,
    CanProtocol,
    CycleCommand,
    Intent,
    ProtocolFault,
    frame_flaw,
)

#: the arm's feedback ids -> the (first) joint they concern (None: the whole arm)
ARM_FEEDBACK_JOINT: dict[int, int | None] = {
    pp.STATUS_FEEDBACK_ID: None,
    **{cid: 2 * k for k, cid in enumerate(pp.JOINT_FEEDBACK_IDS)},
    **{pp.HIGH_SPEED_FEEDBACK_BASE + j + 1: j for j in range(6)},
    **{pp.LOW_SPEED_FEEDBACK_BASE + j + 1: j for j in range(6)},
}

#: a joint target advances by the commanded velocity times the time since the previous one,
#: at most this many periods (a driver that stalled longer does not make the target jump;
#: the lead clip bounds it anyway)
MAX_TARGET_STEP_PERIODS = 4.0


class PiperProtocol(CanProtocol):
    """``speed_percent``: 0x151 speed rate; ``status_timeout`` [s]: liveness timeout of the
    0x2A1 status stream; ``set_limits``: send the driver's joint limits with 0x474;
    ``max_lead`` [rad]: bound on |target - measured position| at rest (plus three periods
    of motion at the commanded speed); ``feedback_rate`` [Hz]: the arm's feedback stream."""

    name = "piper"
    supervises_liveness = True
    #: [rad] the arm's own position servo lags a full-speed reversal by ~0.1 rad (emulated):
    #: frozen joint feedback is caught first by the stall check (its 0x251 speeds go on)
    following_window = 0.25

    def __init__(
        self,
        n_joints: int = 6,
        speed_percent: int = 100,
        status_timeout: float = 0.1,
        set_limits: bool = True,
        max_lead: float = 0.01,
        speed_unit: float = pp.SPEED_LIMIT_UNIT,
        bringup_timeout: float = 2.0,
        feedback_rate: float = 200.0,
    ) -> None:
        if n_joints != 6:
            raise ValueError("the PiPER has 6 joints")
        super().__init__(n_joints)
        self.speed_percent = int(speed_percent)
        self.liveness_timeout = float(status_timeout)
        self.set_limits = bool(set_limits)
        self.max_lead = float(max_lead)
        self.speed_unit = float(speed_unit)
        self.bringup_timeout = float(bringup_timeout)
        self.feedback_period = 1.0 / float(feedback_rate)  # the PiPER streams at ~200 Hz
        self.position_resolution = np.full(6, pp.MILLIDEGREE)
        self.status: pp.PiperStatus | None = None
        self.driver_enabled = np.zeros(6, dtype=bool)
        self._target: np.ndarray | None = None
        self._target_time: float | None = None  # [s] the driver's clock at the last target
        self._intent = Intent.HOLD
        self._estop_requested = False

    def configure(self, link: CanLink, limits, period: float, clock=None) -> None:
        if self.set_limits:
            for j in range(6):
                link.send(*pp.motor_limit_frame(j + 1, limits.q_min[j], limits.q_max[j], limits.v_max[j], self.speed_unit))
        if self.await_first_feedback(
            link,
            period,
            clock,
            frames=lambda: [pp.motion_ctrl_2_frame(self.speed_percent)],
            ready=lambda: bool(self.cache.received.all()) and self.status is not None,
            timeout=self.bringup_timeout,
        ):
            return
        raise BringUpError("first feedback", f"no PiPER joint feedback / status within {self.bringup_timeout} s")

    def encode(self, command: CycleCommand, now: float) -> list[tuple[int, bytes]]:
        self._intent = command.intent
        frames: list[tuple[int, bytes]] = []
        q = self.cache.positions
        if command.intent is Intent.QUICK_STOP:
            self._estop_requested = True
            self._target = None
            frames.append(pp.motion_ctrl_1_frame(pp.EMERGENCY_STOP))
        elif command.intent is Intent.FAULT_RESET:
            self._estop_requested = False
            self._target = None
            frames.append(pp.motion_ctrl_1_frame(pp.EMERGENCY_RESUME))
        elif command.intent is Intent.RUN:
            if not self.enabled():
                self._target = None
                frames.append(pp.motor_enable_frame(pp.MOTOR_ALL, True))
            else:
                step = command.period
                if self._target is None:
                    self._target = q.copy()
                elif self._target_time is not None:
                    # the time since the last target, not the nominal period: a driver whose
                    # cycles come late (a loaded machine) would otherwise command less motion
                    # than its own following-error check integrates, and fault on itself
                    step = min(max(now - self._target_time, 0.0), MAX_TARGET_STEP_PERIODS * command.period)
                self._target_time = now
                v = np.asarray(command.velocities, dtype=float)
                # the lead allowed grows with the speed (feedback is a cycle or two old)
                lead = self.max_lead + 3.0 * np.abs(v) * command.period
                self._target = np.clip(self._target + v * step, q - lead, q + lead)
                frames.extend(pp.joint_ctrl_frames(self._target))
        elif self._target is not None and self.enabled():  # HOLD: keep the last target
            frames.extend(pp.joint_ctrl_frames(self._target))
        frames.append(pp.motion_ctrl_2_frame(self.speed_percent))
        return frames

    def decode(self, msg: can.Message, now: float) -> bool:
        cid = msg.arbitration_id
        cache = self.cache
        std = cid & 0x7FF
        if std in ARM_FEEDBACK_JOINT:  # the arm's own feedback ids: 8-byte classic frames only
            flaw = frame_flaw(msg, 8)
            if flaw is not None:
                raise BadFrame(cid, f"{flaw} on the PiPER's feedback id 0x{std:03X}", ARM_FEEDBACK_JOINT[std])
        elif msg.is_extended_id:
            return False
        if cid in pp.JOINT_FEEDBACK_IDS:
            k = pp.JOINT_FEEDBACK_IDS.index(cid)
            a, b = pp.decode_joint_pair(msg.data)
            cache.positions[2 * k], cache.positions[2 * k + 1] = a, b
            cache.mark_fresh(2 * k, now)
            cache.mark_fresh(2 * k + 1, now)
        elif pp.HIGH_SPEED_FEEDBACK_BASE + 1 <= cid <= pp.HIGH_SPEED_FEEDBACK_BASE + 6:
            speed, _current, _pos = pp.decode_high_speed(msg.data)
            cache.velocities[cid - pp.HIGH_SPEED_FEEDBACK_BASE - 1] = speed
        elif pp.LOW_SPEED_FEEDBACK_BASE + 1 <= cid <= pp.LOW_SPEED_FEEDBACK_BASE + 6:
            j = cid - pp.LOW_SPEED_FEEDBACK_BASE - 1
            status_byte = pp.decode_low_speed(msg.data)[3]
            self.driver_enabled[j] = bool(status_byte & pp.FOC_STATUS_ENABLED)
            self._update_enabled()
        elif cid == pp.STATUS_FEEDBACK_ID:
            status = pp.decode_status(msg.data)
            previous, self.status = self.status, status
            cache.alive[:] = now
            expected_estop = self._estop_requested and status.arm_status == pp.ARM_STATUS_EMERGENCY_STOP
            bad = (status.arm_status != pp.ARM_STATUS_NORMAL and not expected_estop) or status.error_code != 0
            was_bad = previous is not None and (
                (previous.arm_status != pp.ARM_STATUS_NORMAL and not expected_estop) or previous.error_code != 0
            )
            if bad and not was_bad:
                joints = status.communication_error_joints or status.angle_limit_joints
                cache.faults.append(
                    ProtocolFault("arm status", joints[0] if joints else None, status.describe(), status.arm_status)
                )
            self._update_enabled()
        elif cid in (*pp.JOINT_CTRL_IDS, pp.MOTION_CTRL_1_ID, pp.MOTION_CTRL_2_ID, pp.MOTOR_ENABLE_ID, pp.MOTOR_LIMIT_SET_ID):
            pass  # another host's commands (a second controller on the bus shows up here)
        else:
            return False
        cache.frames_in += 1
        return True

    def _update_enabled(self) -> None:
        status = self.status
        normal = status is not None and status.arm_status == pp.ARM_STATUS_NORMAL
        self.cache.enabled[:] = self.driver_enabled & normal
        for j in range(6):
            if status is not None and status.arm_status == pp.ARM_STATUS_EMERGENCY_STOP:
                self.cache.states[j] = "emergency stop"
            elif status is not None and not normal:
                self.cache.states[j] = f"fault: {pp.ARM_STATUS_NAMES.get(status.arm_status, status.arm_status)}"
            else:
                self.cache.states[j] = "enabled" if self.driver_enabled[j] else "disabled"

    def faults_cleared(self) -> bool:
        s = self.status
        return s is not None and s.arm_status == pp.ARM_STATUS_NORMAL and s.error_code == 0

    def shutdown(self, link: CanLink) -> None:
        """Leave the motors ENABLED holding position: a PiPER without torque falls (no
        brakes). Disable it deliberately (0x471) once it rests on its support."""
        self._target = None
