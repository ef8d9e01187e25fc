"""The flight stack's messages as ctypes structures.

Generated from ipc-types by `flightctl schema --python`; do not edit (a test compares this
file with the generator's output and each class with the Rust layout).
"""

import ctypes

LAYOUT_VERSION = 3


class Header(ctypes.Structure):
    """quad_msgs/Header (nested in the messages)."""

    _fields_ = [
        ("tick", ctypes.c_uint64),
        ("sim_time_ns", ctypes.c_uint64),
        ("instance_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
    ]


class RawImu(ctypes.Structure):
    """quad.RawImu.v1 on `quad/raw_imu` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("gyro_dps", ctypes.c_double * 3),
        ("accel_g", ctypes.c_double * 3),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.RawImu.v1"


class Range(ctypes.Structure):
    """quad.Range.v1 on `quad/range` (every 10 ticks, 50 Hz)."""

    _fields_ = [
        ("header", Header),
        ("distance_m", ctypes.c_double),
        ("status", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Range.v1"


class Flow(ctypes.Structure):
    """quad.Flow.v2 on `quad/flow` (every 5 ticks, 100 Hz)."""

    _fields_ = [
        ("header", Header),
        ("flow_rad_s", ctypes.c_double * 2),
        ("window_s", ctypes.c_double),
        ("counts", ctypes.c_int64 * 2),
        ("valid", ctypes.c_uint64),
        ("squal", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Flow.v2"


class Truth(ctypes.Structure):
    """quad.Truth.v1 on `quad/truth` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("position", ctypes.c_double * 3),
        ("velocity", ctypes.c_double * 3),
        ("quaternion", ctypes.c_double * 4),
        ("euler", ctypes.c_double * 3),
        ("body_rates", ctypes.c_double * 3),
        ("rotor_speed", ctypes.c_double * 4),
        ("rotor_thrust", ctypes.c_double * 4),
        ("impact_speed", ctypes.c_double),
        ("on_ground", ctypes.c_uint64),
        ("events", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Truth.v1"


class Battery(ctypes.Structure):
    """quad.Battery.v1 on `quad/battery` (every 5 ticks, 100 Hz)."""

    _fields_ = [
        ("header", Header),
        ("voltage_v", ctypes.c_double),
        ("status", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Battery.v1"


class Tachometer(ctypes.Structure):
    """quad.Tachometer.v1 on `quad/rig/tachometer` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("rotor_speed", ctypes.c_double * 4),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Tachometer.v1"


class ImuCal(ctypes.Structure):
    """quad.ImuCal.v1 on `quad/imu` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("gyro", ctypes.c_double * 3),
        ("accel", ctypes.c_double * 3),
        ("gyro_bias", ctypes.c_double * 3),
        ("win_sum", ctypes.c_double * 3),
        ("win_sumsq", ctypes.c_double * 3),
        ("win_acc_min", ctypes.c_double),
        ("win_acc_max", ctypes.c_double),
        ("win_count", ctypes.c_uint64),
        ("restarts", ctypes.c_uint64),
        ("cal_state", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.ImuCal.v1"


class AttitudeEst(ctypes.Structure):
    """quad.Attitude.v1 on `quad/attitude` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("euler", ctypes.c_double * 3),
        ("rates", ctypes.c_double * 3),
        ("accel_angles", ctypes.c_double * 2),
        ("rho", ctypes.c_double),
        ("mode", ctypes.c_uint64),
        ("valid", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Attitude.v1"


class HeightEst(ctypes.Structure):
    """quad.HeightFlow.v2 on `quad/height` (every 5 ticks, 100 Hz)."""

    _fields_ = [
        ("header", Header),
        ("height", ctypes.c_double),
        ("vz", ctypes.c_double),
        ("v_body", ctypes.c_double * 2),
        ("position", ctypes.c_double * 2),
        ("h_meas", ctypes.c_double),
        ("range_raw", ctypes.c_double),
        ("v_flow_meas", ctypes.c_double * 2),
        ("last_range_tick", ctypes.c_uint64),
        ("last_flow_tick", ctypes.c_uint64),
        ("range_rejected", ctypes.c_uint64),
        ("flow_rejected", ctypes.c_uint64),
        ("height_valid", ctypes.c_uint64),
        ("flow_squal", ctypes.c_uint64),
        ("flow_outliers", ctypes.c_uint64),
        ("range_outliers", ctypes.c_uint64),
        ("range_gate_run", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.HeightFlow.v2"


class Setpoint(ctypes.Structure):
    """quad.Setpoint.v4 on `quad/setpoint` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("height", ctypes.c_double),
        ("position", ctypes.c_double * 2),
        ("yaw", ctypes.c_double),
        ("attitude", ctypes.c_double * 2),
        ("alt_integral", ctypes.c_double),
        ("pos_integral", ctypes.c_double * 2),
        ("phase", ctypes.c_uint64),
        ("phase_tick", ctypes.c_uint64),
        ("override_att", ctypes.c_uint64),
        ("armed", ctypes.c_uint64),
        ("torque_trim", ctypes.c_double * 3),
        ("trim_rates", ctypes.c_double * 3),
        ("trim_applied", ctypes.c_double * 3),
        ("trim_applied_lp", ctypes.c_double * 3),
        ("battery_v", ctypes.c_double),
        ("low_battery_tick", ctypes.c_uint64),
        ("land_reason", ctypes.c_uint64),
        ("mode", ctypes.c_uint64),
        ("last_command", ctypes.c_uint64),
        ("target", ctypes.c_double * 3),
        ("speed", ctypes.c_double),
        ("velocity", ctypes.c_double * 3),
        ("velocity_until", ctypes.c_uint64),
        ("guide_v", ctypes.c_double * 3),
        ("mission_len", ctypes.c_uint64),
        ("mission_index", ctypes.c_uint64),
        ("mission_reached", ctypes.c_uint64),
        ("wp_x", ctypes.c_double * 16),
        ("wp_y", ctypes.c_double * 16),
        ("wp_z", ctypes.c_double * 16),
        ("wp_yaw", ctypes.c_double * 16),
        ("wp_hold", ctypes.c_double * 16),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Setpoint.v4"


class AttitudeCmd(ctypes.Structure):
    """quad.AttitudeCmd.v1 on `quad/attitude_cmd` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("euler", ctypes.c_double * 3),
        ("rates", ctypes.c_double * 3),
        ("accel", ctypes.c_double * 3),
        ("thrust", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.AttitudeCmd.v1"


class ThrustMoments(ctypes.Structure):
    """quad.ThrustMoments.v1 on `quad/thrust_moments` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("thrust", ctypes.c_double),
        ("moments", ctypes.c_double * 3),
        ("armed", ctypes.c_uint64),
        ("phase", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.ThrustMoments.v1"


class MotorPwm(ctypes.Structure):
    """quad.MotorPwm.v3 on `quad/motor_pwm` (every tick, 500 Hz)."""

    _fields_ = [
        ("header", Header),
        ("pwm", ctypes.c_double * 4),
        ("thrust", ctypes.c_double * 4),
        ("rotor_speed", ctypes.c_double * 4),
        ("flags", ctypes.c_uint64),
        ("clamped", ctypes.c_uint64),
        ("battery_v", ctypes.c_double),
        ("compensation", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.MotorPwm.v3"


class StageStatus(ctypes.Structure):
    """quad.StageStatus.v1 on `quad/lifecycle` (event-driven)."""

    _fields_ = [
        ("header", Header),
        ("stage", ctypes.c_uint64),
        ("event", ctypes.c_uint64),
        ("pid", ctypes.c_uint64),
        ("status", ctypes.c_int64),
        ("steps", ctypes.c_uint64),
        ("rejected", ctypes.c_uint64),
        ("layout_version", ctypes.c_uint64),
        ("text", ctypes.c_uint64 * 8),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.StageStatus.v1"


class ObserverAck(ctypes.Structure):
    """quad.ObserverAck.v1 on `quad/observer_ack` (event-driven)."""

    _fields_ = [
        ("header", Header),
        ("lost", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.ObserverAck.v1"


class Command(ctypes.Structure):
    """quad.Command.v1 on `quad/command` (event-driven)."""

    _fields_ = [
        ("header", Header),
        ("id", ctypes.c_uint64),
        ("kind", ctypes.c_uint64),
        ("apply_tick", ctypes.c_uint64),
        ("target", ctypes.c_double * 3),
        ("yaw", ctypes.c_double),
        ("yaw_set", ctypes.c_uint64),
        ("speed", ctypes.c_double),
        ("velocity", ctypes.c_double * 3),
        ("frame", ctypes.c_uint64),
        ("duration_s", ctypes.c_double),
        ("count", ctypes.c_uint64),
        ("wp_x", ctypes.c_double * 16),
        ("wp_y", ctypes.c_double * 16),
        ("wp_z", ctypes.c_double * 16),
        ("wp_yaw", ctypes.c_double * 16),
        ("wp_hold", ctypes.c_double * 16),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.Command.v1"


class CommandAck(ctypes.Structure):
    """quad.CommandAck.v1 on `quad/command_ack` (event-driven)."""

    _fields_ = [
        ("header", Header),
        ("id", ctypes.c_uint64),
        ("kind", ctypes.c_uint64),
        ("accepted", ctypes.c_uint64),
        ("reason", ctypes.c_uint64),
        ("apply_tick", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "quad.CommandAck.v1"


# topic name -> payload class
TOPICS = {
    "quad/raw_imu": RawImu,
    "quad/range": Range,
    "quad/flow": Flow,
    "quad/truth": Truth,
    "quad/battery": Battery,
    "quad/rig/tachometer": Tachometer,
    "quad/imu": ImuCal,
    "quad/attitude": AttitudeEst,
    "quad/height": HeightEst,
    "quad/setpoint": Setpoint,
    "quad/attitude_cmd": AttitudeCmd,
    "quad/thrust_moments": ThrustMoments,
    "quad/motor_pwm": MotorPwm,
    "quad/lifecycle": StageStatus,
    "quad/observer_ack": ObserverAck,
    "quad/command": Command,
    "quad/command_ack": CommandAck,
}

# the base rate and the stage protocol's constants
BASE_RATE_HZ = 500
TICK_S = 0.002
HEARTBEAT_TICKS = 250
RESUME_HISTORY = 128

# stage name -> number (StageStatus.stage)
STAGES = {
    "plant": 0,
    "sensors": 1,
    "attitude": 2,
    "heightflow": 3,
    "controller": 4,
    "mixer": 5,
    "recorder": 6,
    "supervisor": 7,
    "monitor": 8,
    "mavlink": 9,
}

# lifecycle event name -> number (StageStatus.event)
LIFECYCLE = {
    "start": 0,
    "heartbeat": 1,
    "exit": 2,
    "restart": 3,
    "swap": 4,
    "rejected_input": 5,
    "swap_ready": 6,
    "swap_failed": 7,
    "failsafe": 8,
    "handover": 9,
    "low_battery": 10,
    "flow_lost": 11,
}

# topic name -> (divider: published on ticks k % divider == 0, 0: event-driven,
#   history, max_buffer, max_publishers, max_subscribers, max_nodes)
QOS = {
    "quad/raw_imu": (1, 128, 512, 2, 10, 16),
    "quad/range": (10, 128, 512, 2, 10, 16),
    "quad/flow": (5, 128, 512, 2, 10, 16),
    "quad/truth": (1, 128, 512, 2, 10, 16),
    "quad/battery": (5, 128, 512, 2, 10, 16),
    "quad/rig/tachometer": (1, 128, 512, 2, 10, 16),
    "quad/imu": (1, 128, 512, 2, 10, 16),
    "quad/attitude": (1, 128, 512, 2, 10, 16),
    "quad/height": (5, 128, 512, 2, 10, 16),
    "quad/setpoint": (1, 128, 512, 2, 10, 16),
    "quad/attitude_cmd": (1, 128, 512, 2, 10, 16),
    "quad/thrust_moments": (1, 128, 512, 2, 10, 16),
    "quad/motor_pwm": (1, 128, 512, 2, 10, 16),
    "quad/lifecycle": (0, 128, 512, 16, 16, 32),
    "quad/observer_ack": (0, 128, 512, 2, 10, 16),
    "quad/command": (0, 128, 512, 2, 10, 16),
    "quad/command_ack": (0, 128, 512, 2, 10, 16),
}

# the stack's stages: the input each steps on, the inputs joined by tick, the
# inputs read as they come in real time, the outputs (the first is its state), and the
# commands it takes and answers (topics), if any
STACK = {
    "sensors": {"primary": "quad/raw_imu", "secondary": [], "realtime": [], "outputs": ["quad/imu"], "commands": None},
    "attitude": {"primary": "quad/imu", "secondary": [], "realtime": [], "outputs": ["quad/attitude"], "commands": None},
    "heightflow": {"primary": "quad/attitude", "secondary": ["quad/range", "quad/flow"], "realtime": [], "outputs": ["quad/height"], "commands": None},
    "controller": {"primary": "quad/attitude", "secondary": ["quad/height", "quad/battery"], "realtime": [], "outputs": ["quad/setpoint", "quad/attitude_cmd", "quad/thrust_moments"], "commands": ["quad/command", "quad/command_ack"]},
    "mixer": {"primary": "quad/thrust_moments", "secondary": ["quad/battery"], "realtime": ["quad/attitude", "quad/raw_imu"], "outputs": ["quad/motor_pwm"], "commands": None},
}

# topic name -> what its consumers check (ipc-types' Message::LIMITS): (field, label,
#   limit), every value of the field finite with |v| <= limit
LIMITS = {
    "quad/raw_imu": [("gyro_dps", "gyro_dps", 100000.0), ("accel_g", "accel_g", 1000.0)],
    "quad/range": [("distance_m", "distance_m", 100.0)],
    "quad/flow": [("flow_rad_s", "flow_rad_s", 1000.0), ("window_s", "window_s", 1.0)],
    "quad/truth": [],
    "quad/battery": [("voltage_v", "voltage_v", 100.0)],
    "quad/rig/tachometer": [("rotor_speed", "rotor_speed", 100000.0)],
    "quad/imu": [("gyro", "gyro", 1000.0), ("accel", "accel", 10000.0), ("gyro_bias", "gyro_bias", 10.0)],
    "quad/attitude": [("euler", "euler", 10000.0), ("rates", "rates", 1000.0), ("accel_angles", "accel_angles", 10000.0), ("rho", "rho", 1.0)],
    "quad/height": [("height", "height", 1000.0), ("vz", "vz", 1000.0), ("v_body", "v_body", 1000.0), ("position", "position", 10000.0)],
    "quad/setpoint": [("height", "height", 1000.0), ("position", "position", 10000.0), ("yaw", "yaw", 10000.0)],
    "quad/attitude_cmd": [("euler", "euler", 1000.0), ("thrust", "thrust", 1000.0)],
    "quad/thrust_moments": [("thrust", "thrust", 100.0), ("moments", "moments", 10.0)],
    "quad/motor_pwm": [("pwm", "pwm", 10000.0), ("thrust", "thrust", 1000.0)],
    "quad/lifecycle": [],
    "quad/observer_ack": [],
    "quad/command": [("target", "target", 1000.0), ("yaw", "yaw", 1000.0), ("speed", "speed", 1000.0), ("velocity", "velocity", 1000.0), ("duration_s", "duration_s", 1000000.0), ("wp_x", "waypoints", 1000000.0), ("wp_y", "waypoints", 1000000.0), ("wp_z", "waypoints", 1000000.0), ("wp_yaw", "waypoints", 1000000.0), ("wp_hold", "waypoints", 1000000.0)],
    "quad/command_ack": [],
}
_LIMITS_OF = {TOPICS[t]: v for t, v in LIMITS.items()}


def validate(msg):
    """None when `msg` is valid (Message::validate), else the label and value of the first
    value that is NaN, infinite or beyond its limit."""
    for field, label, limit in _LIMITS_OF[type(msg)]:
        v = getattr(msg, field)
        for x in (v,) if isinstance(v, float) else v:
            if not abs(x) <= limit:  # (NaN compares false)
                return label, x
    return None
