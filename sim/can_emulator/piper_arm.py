"""An emulated AgileX PiPER arm controller (frames of :mod:`hal.can.piper`) over a joint
model (the MuJoCo arm for real physics; the UR5e model stands in for the PiPER's
geometry: the protocol does not depend on it).

Behaviour emulated: standby until a 0x151 frame selects CAN command mode; motors enabled
by 0x471; joint targets 0x155..0x157 (clamped to the 0x474 limits) followed by a position
servo (velocity = feed-forward of the target rate + ``kp`` x error, within the joint speed
limit); emergency stop 0x150 (0x01: brake at ``a_stop`` and hold, targets ignored;
0x02: resume); feedback 0x2A1 status, 0x2A5..0x2A7 positions, 0x251..0x256 speeds,
0x261..0x266 driver status.  With the stepped clock, each 0x151 frame (the last frame
of the driver's cycle) advances the physics one period and answers with the feedback;
with the real-time clock the feedback streams at ``feedback_rate`` [Hz].
"""

from __future__ import annotations

import can
import numpy as np

from hal.can import piper as pp
from sim.can_emulator.base import EmulatedCanArm


#: the targets' feed-forward holds this many periods after the last set of targets (a real
#: servo interpolates its master's targets): the driver's cycles on a loaded 2-core machine
#: came up to 37 ms apart at 100 Hz (p99 34 ms; two CPU burners, the driver at nice 10)
FEED_FORWARD_HOLD_PERIODS = 4.0


class EmulatedPiperArm(EmulatedCanArm):
    """``joints``: a 6-joint JointModel; ``v_max`` [rad/s], ``a_stop`` [rad/s^2]: default
    speed limit and emergency-stop deceleration; ``kp`` [1/s], ``a_servo`` [rad/s^2]:
    position servo gain and the deceleration its error correction allows; ``priority``: of
    its threads (:class:`~sim.can_emulator.base.EmulatedCanArm`)."""

    def __init__(
        self,
        bus: can.BusABC,
        joints,
        clock: str = "stepped",
        period: float = 0.004,
        physics_dt: float = 0.002,
        v_max=3.0,
        a_stop=10.0,
        kp: float = 40.0,
        a_servo: float = 2.0,
        feedback_rate: float = 200.0,
        priority: str = "none",
    ) -> None:
        if joints.n != 6:
            raise ValueError("the PiPER has 6 joints")
        super().__init__(bus, joints, clock, period, physics_dt, priority)
        self.v_max = np.broadcast_to(np.asarray(v_max, dtype=float), (6,)).copy()
        self.a_stop = np.broadcast_to(np.asarray(a_stop, dtype=float), (6,)).copy()
        self.q_min = np.full(6, -np.inf)
        self.q_max = np.full(6, np.inf)
        self.kp = float(kp)
        self.a_servo = float(a_servo)
        self.feedback_period = 1.0 / float(feedback_rate)
        self.ctrl_mode = pp.CTRL_MODE_STANDBY
        self.enabled = np.zeros(6, dtype=bool)
        self.emergency_stop = False
        self.target = joints.positions()
        self._target_rate = np.zeros(6)
        self._last_target_time = 0.0
        self._rate_dt = self.period
        self._setpoint = np.zeros(6)
        self._last_feedback = -np.inf
        self.status_silenced = False
        self.error_code = 0

    def on_frame(self, msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        with self.lock:
            if cid == pp.MOTION_CTRL_2_ID and len(data) >= 4:
                self.ctrl_mode = data[0]
                if self.clock == "stepped":
                    self.advance_locked(self.period)
                    self.send_feedback()
            elif cid in pp.JOINT_CTRL_IDS and len(data) == 8:
                if self.ctrl_mode == pp.CTRL_MODE_CAN and not self.emergency_stop:
                    k = pp.JOINT_CTRL_IDS.index(cid)
                    pair = np.array(pp.decode_joint_pair(data))
                    j = slice(2 * k, 2 * k + 2)
                    new = np.clip(pair, self.q_min[j], self.q_max[j])
                    if k == 0:  # a new set of targets: the time since the previous set
                        self._rate_dt = max(self.time - self._last_target_time, self.period)
                        self._last_target_time = self.time
                    self._target_rate[j] = (new - self.target[j]) / self._rate_dt
                    self.target[j] = new
            elif cid == pp.MOTOR_ENABLE_ID and len(data) >= 2:
                on = data[1] == pp.MOTOR_ENABLE
                joints = range(6) if data[0] == pp.MOTOR_ALL else ([data[0] - 1] if 1 <= data[0] <= 6 else [])
                for j in joints:
                    if on and not self.enabled[j]:
                        self.target[j] = self.joints.positions()[j]
                        self._target_rate[j] = 0.0
                    self.enabled[j] = on
            elif cid == pp.MOTION_CTRL_1_ID and len(data) >= 1:
                if data[0] == pp.EMERGENCY_STOP:
                    self.emergency_stop = True
                elif data[0] == pp.EMERGENCY_RESUME:
                    self.emergency_stop = False
                    self.target = self.joints.positions()
                    self._target_rate[:] = 0.0
            elif cid == pp.MOTOR_LIMIT_SET_ID and len(data) >= 7:
                joint, lo, hi, vmax = pp.decode_motor_limit(data)
                if 1 <= joint <= 6:
                    self.q_min[joint - 1], self.q_max[joint - 1] = lo, hi
                    self.v_max[joint - 1] = vmax

    def physics_step(self, h: float) -> None:
        q = self.joints.positions()
        if self.emergency_stop:
            step = self.a_stop * h
            self._setpoint = np.sign(self._setpoint) * np.maximum(np.abs(self._setpoint) - step, 0.0)
        else:
            # feed-forward of the targets' rate while they come: a master late by a few periods
            # keeps the joints at its rate; silent for longer, the targets hold still
            ff = self._target_rate if self.time - self._last_target_time < FEED_FORWARD_HOLD_PERIODS * self.period else 0.0
            # position error closed with a "square-root" controller: linear (kp) near the
            # target, never faster than braking at a_servo allows, so no limit cycle
            # against the drives' acceleration limit
            e = self.target - q
            v = ff + np.sign(e) * np.minimum(self.kp * np.abs(e), np.sqrt(2.0 * self.a_servo * np.abs(e)))
            self._setpoint = np.where(self.enabled, np.clip(v, -self.v_max, self.v_max), 0.0)
        self.joints.command(self._setpoint)
        self.joints.advance(h)
        self.time += h
        if self.joints.fault() is not None:
            self.error_code |= 0x3F  # joint status error on every joint
        if self.clock == "realtime" and self.time - self._last_feedback >= self.feedback_period - 1e-9:
            self.send_feedback()

    def send_feedback(self) -> None:
        """One round of feedback. The joint positions go last: a driver that has them
        (its "feedback complete") has every other frame of the round too."""
        self._last_feedback = self.time
        q, v = self.joints.positions(), self.joints.velocities()
        if not self.status_silenced:
            arm_status = pp.ARM_STATUS_EMERGENCY_STOP if self.emergency_stop else pp.ARM_STATUS_NORMAL
            if self.error_code:
                arm_status = 0x09  # joint status error
            status = pp.PiperStatus(self.ctrl_mode, arm_status, pp.MOVE_MODE_J, 0, 0, 0, self.error_code)
            self.send(*pp.status_frame(status))
        for j in range(6):
            self.send(*pp.high_speed_frame(j + 1, v[j], 0.0, pp.rad_to_millidegrees(q[j])))
            self.send(*pp.low_speed_frame(j + 1, bool(self.enabled[j])))
        for cid, data in pp.joint_feedback_frames(q):
            self.send_feedback_frame(cid, data)

    def feedback_axes(self, arbitration_id: int) -> tuple[int, ...]:
        if arbitration_id in pp.JOINT_FEEDBACK_IDS:
            k = pp.JOINT_FEEDBACK_IDS.index(arbitration_id)
            return (2 * k, 2 * k + 1)
        return ()

    def states(self) -> list[str]:
        with self.lock:
            if self.emergency_stop:
                return ["emergency stop"] * 6
            return ["enabled" if e else "disabled" for e in self.enabled]

    def inject_joint_error(self, joint: int) -> None:
        """Joint ``joint`` reports a communication error in the 0x2A1 status."""
        with self.lock:
            self.error_code |= 1 << joint
