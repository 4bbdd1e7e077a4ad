"""How long an input may be silent before it stops the arm: a few periods of its producer.

Each consumer knows the rate its producer sends at (a flag that defaults to the producer's
own default rate) and calls an input *stale* after ``periods / rate`` [s]:

=============  ==========  ==============================  =======  ===============
input          consumer    producer (default rate)         periods  default timeout
=============  ==========  ==============================  =======  ===============
command        hal         controller ``--rate`` (100 Hz)  5        0.05 s
joint state    controller  hal ``--rate`` (100 Hz)         5        0.05 s
feature set    controller  camera and vision (30 Hz)       2        0.067 s
=============  ==========  ==============================  =======  ===============

Why these numbers: the arm must be at rest within :data:`STOP_TIME_GOAL` of a loss, and
time to rest = detection + braking at the deceleration limit (``v / a_max``). The UR5e
brakes at 4 rad/s² (base joints), so a servo speed of 0.2 rad/s takes 0.045 s: the
detection gets the other ~0.05 s. Five periods of a 100 Hz producer are 0.05 s; at 30 Hz
one period is already 0.033 s, so the feature timeout gets two (stale 0.033–0.067 s after
the last frame, whatever the phase of the loss). A timeout under :data:`MIN_PERIODS`
periods of its producer is refused: one message a little late would stop the arm.

Stale inputs stop the arm like MoveIt Servo halts on stale commands
(``incoming_command_timeout``) and a CiA 402 drive reacts to a lost connection (object
0x6007, *abort connection option code*): the consumer stops without waiting for the producer
to say anything.
"""

from __future__ import annotations

from hal.runtime.cli_args import UsageError

#: a loss of any input puts the arm at rest within this [s] (at servo speeds up to
#: ``(STOP_TIME_GOAL - detection) * a_max``)
STOP_TIME_GOAL = 0.1
#: the HAL's command timeout, in periods of the controller
COMMAND_PERIODS = 5
#: the controller's joint-state timeout, in periods of the HAL
STATE_PERIODS = 5
#: the controller's feature timeout, in periods of the camera / vision
FEATURE_PERIODS = 2
#: the shortest timeout accepted, in periods of its producer
MIN_PERIODS = 2
#: HAL periods a stop takes beyond detection and braking: the cycle that sees the loss, the
#: last step of the ramp to zero, the joint state that shows the arm at rest
LOOP_PERIODS = 3
#: the rate feature sets come at by default [Hz]: the camera's (``vservo camera --rate``,
#: ``vservo hal --camera-rate``)
FEATURE_RATE_HZ = 30.0


def stale_after(periods: float, rate_hz: float) -> float:
    """The timeout [s] of an input produced at ``rate_hz`` [Hz], stale after ``periods`` periods."""
    return periods / rate_hz


def checked_timeout(option: str, timeout: float | None, periods: float, rate_hz: float, rate_option: str, producer: str) -> float:
    """``timeout`` [s] (None: ``periods`` periods of ``rate_hz``), refused (:class:`UsageError` on
    ``option``) when it is shorter than :data:`MIN_PERIODS` periods of its ``producer``
    running at ``rate_hz`` [Hz] (the flag ``rate_option``)."""
    if timeout is None:
        return stale_after(periods, rate_hz)
    shortest = stale_after(MIN_PERIODS, rate_hz)
    if timeout < shortest - 1e-12:
        raise UsageError(option, f"{timeout:g} s is shorter than {MIN_PERIODS} periods of the {producer} at {rate_hz:g} Hz ({shortest:.3g} s; {rate_option}): "
                                 "one message a little late would stop the arm")  # fmt: skip
    return float(timeout)


def stop_time_bound(detection_s: float, braking_s: float, hal_rate_hz: float = 100.0) -> float:
    """The longest time [s] from a loss to the arm at rest that the mechanism allows: the
    detection (a timeout [s]), the braking at the deceleration limit from the speed at the loss
    [s], and :data:`LOOP_PERIODS` periods of the HAL at ``hal_rate_hz``. It is within
    :data:`STOP_TIME_GOAL` only while ``braking_s`` leaves room: 0.1 s - 0.05 s - 0.03 s at the
    defaults, 0.02 s of braking, about 0.1 rad/s on the UR5e's base joints after a frozen
    controller (module doc)."""
    return detection_s + braking_s + LOOP_PERIODS / hal_rate_hz
