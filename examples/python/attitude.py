"""The attitude estimator in Python: a port of services/attitude/src/lib.rs (the complementary
filter of the write-up, rho from gains.toml), run as the stack's `attitude` stage:

    flightctl run --stage-python attitude=examples/python/attitude.py

Same arithmetic in the same order as the Rust library (IEEE doubles, libm's atan2 and sqrt), so
its outputs are bit-identical to the Rust stage's. The driver validates its input samples as the
Rust shell does: a rejected one is answered with the last estimate, stamped with its tick.
"""

import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../python"))
from quadstack import messages as m  # noqa: E402
from quadstack import stage  # noqa: E402

CAL_VALID = 1  # ipc_types::cal_state::VALID


def accel_angles(a):
    roll = math.atan2(a[1], a[2])
    pitch = math.atan2(-a[0], math.sqrt(a[1] * a[1] + a[2] * a[2]))
    return roll, pitch


class Estimator:
    def __init__(self, config, last=None):
        e = config["gains"]["attitude_estimator"]
        self.complementary = e["mode"] == "complementary"
        self.rho = float(e["rho"])
        self.out = m.AttitudeEst()
        self.last_tick = None
        if last is not None:
            self.out = m.AttitudeEst.from_buffer_copy(last)
            self.last_tick = last.header.tick


def fresh(config):
    return Estimator(config)


def resume(config, last):
    return Estimator(config, last)


def step(e, imu, _joined):
    acc = accel_angles(imu.accel)
    if e.last_tick is not None and imu.header.tick > e.last_tick:
        dt = (imu.header.tick - e.last_tick) * m.TICK_S
    else:
        dt = m.TICK_S
    e.last_tick = imu.header.tick
    o = e.out
    if imu.cal_state != CAL_VALID:
        o.euler[0], o.euler[1], o.euler[2] = acc[0], acc[1], 0.0
        o.valid = 0
    else:
        o.valid = 1
        rho = e.rho if e.complementary else 0.0
        for i in range(2):
            o.euler[i] = (1.0 - rho) * (o.euler[i] + imu.gyro[i] * dt) + rho * acc[i]
        o.euler[2] += imu.gyro[2] * dt
    o.header = imu.header
    o.rates[:] = imu.gyro[:]
    o.accel_angles[0], o.accel_angles[1] = acc
    o.rho = e.rho
    o.mode = 1 if e.complementary else 0
    return (m.AttitudeEst.from_buffer_copy(o),)


if __name__ == "__main__":
    stage.main("attitude", fresh, resume, step)
