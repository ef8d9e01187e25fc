"""The controller in Python: a port of services/controller (the commander's phases, commands
and acks, missions and the setpoint's motion; the hover outer loop; the cascaded attitude loop
with its torque trim) and of the shell's controller logic (services/stages/src/logic.rs: the
answer to a rejected estimate, the landing announcements), run as the stack's `controller`
stage:

    flightctl run --mission config/square.toml --stage-python controller=examples/python/controller.py

Same arithmetic in the same order as the Rust library: IEEE doubles (the Rust code has no f32),
the same libm functions (math.sin, cos, exp and sqrt are glibc's, as Rust's std calls them on
Linux; sqrt is correctly rounded in both), Rust's `round` (half away from zero), `rem_euclid`,
`clamp`, `min` and `max` reproduced below, so that a lockstep flight with it is bit-identical
to the Rust controller's. Every integrator and the mission state live in the published
Setpoint, so a restarted or swapped-in instance carries on from the last one.
"""

import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../python"))
from quadstack import messages as m  # noqa: E402
from quadstack import stage  # noqa: E402

# ipc_types' constants
WAIT_CAL, SPIN_UP, TAKE_OFF, HOVER, LAND, LANDED, IDLE, ARMED = range(8)  # phase
MODE_MISSION, MODE_COMMANDED = 0, 1  # mode
LAND_MISSION, LAND_LOW_BATTERY, LAND_FLOW_LOST = 0, 1, 2  # land_reason
ARM, DISARM, TAKEOFF, CMD_LAND, HOLD, GOTO, VELOCITY, MISSION = range(1, 9)  # command_kind
FRAME_WORLD, FRAME_BODY = 0, 1  # frame
(R_NONE, R_UNKNOWN, R_NOT_CALIBRATED, R_OUTSIDE_FENCE, R_NOT_FLYING, R_FLYING, R_LANDING,
 R_BAD_VALUE, R_DONE) = range(9)  # reject
BATTERY_VALID = 0  # battery_status::VALID
MAX_WAYPOINTS = 16
TICK_S = m.TICK_S
TICK_NS = 2_000_000
HEIGHT_DIVIDER = m.QOS["quad/height"][0]

# controller::HEIGHT_STALE_S, POS_INTEGRAL_MAX
HEIGHT_STALE_S = 0.1
POS_INTEGRAL_MAX = 0.5

PI = math.pi
TAU = 2.0 * math.pi


# ---- Rust's f64 operations, as they behave on the values the controller sees


def fmin(a, b):
    return b if b < a else a


def fmax(a, b):
    return b if b > a else a


def clamp(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def cascade_angle(tau_rate, tau_angle, motor_tau, delay, w):
    """quad_config's Cascade::angle: |L_a| and its phase at w."""
    x = w * motor_tau
    mag = 1.0 / (w * tau_rate * math.sqrt(1.0 + x * x))
    p = -0.5 * PI - math.atan(x) - w * delay
    re, im = 1.0 + mag * math.cos(p), mag * math.sin(p)
    return mag / math.sqrt(re * re + im * im) / (w * tau_angle), p - math.atan2(im, re) - 0.5 * PI


def margin(loop):
    """quad_config::margin: the phase margin at the last crossover of |L| = 1, deg."""
    w, last = 0.1, None
    for _ in range(237):
        if loop(w)[0] >= 1.0:
            last = w
        w *= 1.05
    if last is None:
        return 180.0
    lo, hi = last, last * 1.05
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if loop(mid)[0] >= 1.0:
            lo = mid
        else:
            hi = mid
    return 180.0 + loop(0.5 * (lo + hi))[1] * (180.0 / PI)


def cascade_scale(tau_rate, tau_angle, motor_tau, delay, margin_deg):
    """quad_config::cascade_scale: the smallest common slow-down of the cascade that leaves its
    angle loop `margin_deg` of phase."""

    def ok(f):
        return margin(lambda w: cascade_angle(tau_rate * f, tau_angle * f, motor_tau, delay, w)) >= margin_deg

    if margin_deg <= 0.0 or tau_rate <= 0.0 or tau_angle <= 0.0 or ok(1.0):
        return 1.0
    hi = 2.0
    while not ok(hi) and hi < 1e3:
        hi *= 2.0
    lo = hi / 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


def rem_euclid(a, b):
    r = math.fmod(a, b)
    return r + abs(b) if r < 0.0 else r


def rust_round(x):
    """f64::round: half away from zero."""
    r = math.floor(abs(x))
    if abs(x) - r >= 0.5:
        r += 1.0
    return math.copysign(r, x)


def wrap(a):
    return rem_euclid(a + PI, TAU) - PI


def norm(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def stopping_point(here, v, accel):
    speed = norm(v)
    return [here[i] + v[i] * speed / accel for i in range(3)]


def header_at(tick):
    h = m.Header()
    h.tick = tick
    h.sim_time_ns = tick * TICK_NS
    return h


# ---- the configuration the controller reads (quad_config), as floats


class Config:
    def __init__(self, cfg):
        g, v = cfg["gains"], cfg["vehicle"]
        f = float
        self.mass, self.gravity = f(v["mass"]), f(v["gravity"])
        self.inertia = [f(x) for x in v["inertia"]]
        self.arm_length, self.yaw_torque_ratio = f(v["arm_length"]), f(v["yaw_torque_ratio"])
        self.kappa = f(v["kappa"])
        self.thrust_factor = [[f(a), f(b)] for a, b in v.get("thrust_factor", [])]
        self.pwm_offset, self.pwm_slope = f(v["pwm_offset"]), f(v["pwm_slope"])
        self.motor_tau_up, self.motor_tau_down = f(v["motor_tau_up"]), f(v["motor_tau_down"])
        self.mission = {k: (f(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else x)
                        for k, x in g["mission"].items()}
        self.mission["waypoints"] = [[f(x) for x in w] for w in g["mission"]["waypoints"]]
        self.mission["attitude_steps"] = [[f(x) for x in s] for s in g["mission"]["attitude_steps"]]
        self.hover = {k: (x if isinstance(x, bool) else f(x)) for k, x in g["hover"].items()}
        self.battery = {k: (x if isinstance(x, bool) else f(x)) for k, x in g["battery"].items()}
        c = g["commander"]
        self.fence_min = [f(x) for x in c["fence_min"]]
        self.fence_max = [f(x) for x in c["fence_max"]]
        self.speed, self.max_speed, self.accel = f(c["speed"]), f(c["max_speed"]), f(c["accel"])
        self.reach_m, self.max_duration_s = f(c["reach_m"]), f(c["max_duration_s"])
        ac = g["attitude_control"]
        self.max_tilt_deg = f(ac["max_tilt_deg"])
        self.torque_trim_fraction = f(ac["torque_trim_fraction"])
        # StackConfig::effective_motor_tau and attitude_gains
        target = f(g["mixer"]["lag_target_s"])

        def eff(t):
            return fmin(t, target) if target > 0.0 else t

        lag = 0.5 * (eff(self.motor_tau_up) + eff(self.motor_tau_down))
        scale = [cascade_scale(f(ac["tau_rate"][i]), f(ac["tau_angle"][i]), lag,
                               f(ac["loop_delay_s"]), f(ac["phase_margin_deg"])) for i in range(3)]
        self.tau_rate = [f(t) * scale[i] for i, t in enumerate(ac["tau_rate"])]
        self.tau_angle = [f(t) * scale[i] for i, t in enumerate(ac["tau_angle"])]
        self.torque_trim_s = [f(t) * scale[i] for i, t in enumerate(ac["torque_trim_s"])]
        self.motor_tau = lag

    def inside(self, p):
        return all(self.fence_min[i] <= p[i] <= self.fence_max[i] for i in range(3))

    def factor_at(self, omega):
        t = self.thrust_factor
        n = len(t)
        if n == 0:
            return 1.0
        if omega <= t[0][0]:
            return t[0][1]
        if omega >= t[n - 1][0]:
            return t[n - 1][1]
        i = next((j for j in range(n - 1) if omega <= t[j + 1][0]), 0)
        a, b = t[i], t[i + 1]
        return a[1] + (b[1] - a[1]) * (omega - a[0]) / (b[0] - a[0])

    def thrust_of(self, omega):
        return self.kappa * omega * omega * self.factor_at(omega)

    def omega_of_pwm(self, pwm):
        return fmax((pwm - self.pwm_offset) / self.pwm_slope, 0.0)


def trim_limits(c):
    headroom = 4.0 * c.thrust_of(c.omega_of_pwm(255.0)) / c.mass - c.gravity
    a = c.hover["trim_authority"] * c.gravity
    return (-a, fmin(a, 0.5 * fmax(headroom, 0.0)))


def torque_trim_limits(c):
    w = c.mass * c.gravity * c.torque_trim_fraction
    lever = [c.arm_length, c.arm_length, c.yaw_torque_ratio]
    return [w * lever[i] / c.inertia[i] for i in range(3)]


def put(arr, values):
    for i, x in enumerate(values):
        arr[i] = x


class Controller:
    """controller::Controller, with the shell's state (the last output, the announced reason)."""

    def __init__(self, config):
        self.cfg = Config(config)
        self.trim = trim_limits(self.cfg)
        self.torque_trim = torque_trim_limits(self.cfg)
        self.sp = m.Setpoint()
        self.height = None
        self.hover_tick = None
        self.last = None  # the last outputs (the answer to a rejected estimate)
        self.reason = LAND_MISSION
        self.load_configured_mission()
        self.sp.target[2] = self.cfg.mission["takeoff_height"]
        self.sp.speed = self.cfg.speed

    # ---- commander.rs

    def load_configured_mission(self):
        rows = self.cfg.mission["waypoints"]
        sp = self.sp
        sp.mission_len = min(len(rows), MAX_WAYPOINTS)
        for i, w in enumerate(rows[:MAX_WAYPOINTS]):
            sp.wp_x[i] = w[0]
            sp.wp_y[i] = w[1]
            sp.wp_z[i] = w[2]
            sp.wp_yaw[i] = math.radians(w[3])
            sp.wp_hold[i] = w[4]

    def airborne(self):
        return self.sp.phase in (TAKE_OFF, HOVER)

    def command(self, c, tick):
        if c.id <= self.sp.last_command:
            return None
        self.sp.last_command = c.id
        if m.validate(c) is not None:
            why = R_BAD_VALUE
        else:
            why = self.apply(c, tick)
        a = m.CommandAck()
        a.header = header_at(tick)
        a.id = c.id
        a.kind = c.kind
        a.accepted = 1 if why is None else 0
        a.reason = R_NONE if why is None else why
        a.apply_tick = c.apply_tick
        return a

    def apply(self, c, tick):
        """None: accepted; else the reason of the refusal."""
        k = self.cfg
        sp = self.sp
        if not (ARM <= c.kind <= MISSION):
            return R_UNKNOWN
        p = sp.phase
        if p == WAIT_CAL:
            return R_NOT_CALIBRATED
        if p == LANDED:
            return R_DONE
        if p == LAND and sp.land_reason != LAND_MISSION and c.kind != CMD_LAND:
            return R_LANDING
        if c.speed == 0.0:
            speed = k.speed
        elif c.speed > 0.0 and c.speed <= k.max_speed:
            speed = c.speed
        else:
            return R_BAD_VALUE
        ground = p in (IDLE, ARMED, SPIN_UP)
        if c.kind == ARM:
            if p == IDLE:
                self.enter(ARMED, tick)
            elif p in (ARMED, SPIN_UP):
                pass
            else:
                return R_FLYING
        elif c.kind == DISARM:
            if p in (IDLE, ARMED, SPIN_UP):
                self.enter(IDLE, tick)
            else:
                return R_FLYING
        elif c.kind == TAKEOFF:
            if not ground:
                return R_FLYING
            h = c.target[2]
            if not (h > 0.0 and k.inside([sp.position[0], sp.position[1], h])):
                return R_OUTSIDE_FENCE
            sp.mode = MODE_COMMANDED
            sp.mission_len = 0
            put(sp.target, [sp.position[0], sp.position[1], h])
            sp.speed = speed
            self.enter(TAKE_OFF if p == ARMED else SPIN_UP, tick)
        elif c.kind == CMD_LAND:
            if p == LAND:
                pass
            elif p in (TAKE_OFF, HOVER):
                sp.mode = MODE_COMMANDED
                sp.velocity_until = 0
                h = self.height.height if self.height is not None else sp.height
                self.land_from(tick, h)
            else:
                return R_NOT_FLYING
        else:  # HOLD, GOTO, VELOCITY, MISSION
            if not self.airborne():
                return R_NOT_FLYING
            here = [sp.position[0], sp.position[1], sp.height]
            if c.kind == HOLD:
                target = stopping_point(here, list(sp.guide_v), k.accel)
            elif c.kind == GOTO:
                target = list(c.target)
            else:
                target = here
            if not k.inside(target):
                return R_OUTSIDE_FENCE
            velocity = [0.0, 0.0, 0.0]
            until = 0
            if c.kind == VELOCITY:
                v = list(c.velocity)
                if (norm(v) > k.max_speed
                        or not (c.duration_s > 0.0 and c.duration_s <= k.max_duration_s)
                        or c.frame > FRAME_BODY):
                    return R_BAD_VALUE
                if c.frame == FRAME_BODY:
                    s, co = math.sin(sp.yaw), math.cos(sp.yaw)
                    velocity = [co * v[0] - s * v[1], s * v[0] + co * v[1], v[2]]
                else:
                    velocity = v
                until = tick + int(rust_round(c.duration_s / TICK_S))
            mission_len = 0
            if c.kind == MISSION:
                n = c.count
                if n == 0 or n > MAX_WAYPOINTS or any(h < 0.0 for h in c.wp_hold):
                    return R_BAD_VALUE
                if any(not k.inside([c.wp_x[i], c.wp_y[i], c.wp_z[i]]) for i in range(n)):
                    return R_OUTSIDE_FENCE
                mission_len = n
            sp.mode = MODE_COMMANDED
            put(sp.target, target)
            sp.speed = speed
            put(sp.velocity, velocity)
            sp.velocity_until = until
            sp.mission_len = mission_len
            sp.mission_index = 0
            sp.mission_reached = 0
            if c.kind == MISSION:
                put(sp.wp_x, c.wp_x)
                put(sp.wp_y, c.wp_y)
                put(sp.wp_z, c.wp_z)
                put(sp.wp_yaw, c.wp_yaw)
                put(sp.wp_hold, c.wp_hold)
                sp.yaw = sp.wp_yaw[0]
            if c.kind == GOTO and c.yaw_set == 1:
                sp.yaw = c.yaw
            if p == TAKE_OFF:
                self.enter(HOVER, tick)
        return None

    def guide(self, tick, est):
        k = self.cfg
        reach, accel = k.reach_m, k.accel
        sp = self.sp
        v_before = list(sp.guide_v)
        guide_v = list(sp.guide_v)
        here = [sp.position[0], sp.position[1], sp.height]
        commanded = sp.velocity_until > tick
        mission = sp.mission_index < sp.mission_len
        if mission:
            i = sp.mission_index
            put(sp.target, [sp.wp_x[i], sp.wp_y[i], sp.wp_z[i]])
        if not commanded and sp.velocity_until != 0:
            put(sp.target, stopping_point(here, guide_v, accel))
            put(sp.velocity, [0.0, 0.0, 0.0])
            sp.velocity_until = 0
        target = list(sp.target)
        d = [target[i] - here[i] for i in range(3)]
        dist = norm(d)
        if commanded:
            want = list(sp.velocity)
        elif dist > 0.0:
            v = fmin(sp.speed, math.sqrt(accel * dist))
            want = [d[i] / dist * v for i in range(3)]
        else:
            want = [0.0, 0.0, 0.0]
        dv = [want[i] - guide_v[i] for i in range(3)]
        n, most = norm(dv), accel * TICK_S
        scale = most / n if n > most else 1.0
        v = [guide_v[i] + dv[i] * scale for i in range(3)]
        step = [v[i] * TICK_S for i in range(3)]
        arrived = not commanded and (dist <= norm(step) or (dist < 1e-4 and norm(v) < 2.0 * most))
        if arrived:
            put(sp.guide_v, [0.0, 0.0, 0.0])
            after = target
        else:
            put(sp.guide_v, v)
            p = [here[i] + step[i] for i in range(3)]
            after = [clamp(p[i], k.fence_min[i], k.fence_max[i]) for i in range(3)]
        if commanded:
            put(sp.target, after)
        sp.position[0], sp.position[1] = after[0], after[1]
        sp.height = after[2]
        if mission and arrived:
            i = sp.mission_index
            close = est is not None and norm([est[j] - sp.target[j] for j in range(3)]) <= reach
            if sp.mission_reached == 0 and close:
                sp.mission_reached = max(tick, 1)
            held = sp.mission_reached > 0 and (tick - sp.mission_reached) * TICK_S >= sp.wp_hold[i]
            if held:
                sp.mission_index += 1
                sp.mission_reached = 0
                if sp.mission_index < sp.mission_len:
                    sp.yaw = sp.wp_yaw[sp.mission_index]
        return (
            [(after[i] - here[i]) / TICK_S for i in range(3)],
            [(sp.guide_v[i] - v_before[i]) / TICK_S for i in range(3)],
        )

    def mission_flown(self):
        return self.sp.mission_len > 0 and self.sp.mission_index >= self.sp.mission_len

    # ---- lib.rs

    def secs(self, now, since):
        return max(now - since, 0) * TICK_S

    def land_from(self, tick, h_est):
        self.sp.height = fmin(self.sp.height, fmax(h_est, 0.0))
        self.enter(LAND, tick)

    def takeoff_s(self):
        mi = self.cfg.mission
        return mi["takeoff_s"] * (self.sp.target[2] / mi["takeoff_height"])

    def enter(self, p, tick):
        self.sp.phase = p
        self.sp.phase_tick = tick
        if p == HOVER:
            self.hover_tick = tick

    def battery(self, b):
        if b.status != BATTERY_VALID or m.validate(b) is not None:
            return
        v = self.sp.battery_v
        self.sp.battery_v = b.voltage_v if v == 0.0 else v + self.cfg.battery["filter"] * (b.voltage_v - v)

    def step(self, att, height, battery):
        cfg = self.cfg
        sp = self.sp
        if height is not None:
            self.height = m.HeightEst.from_buffer_copy(height)
        if battery is not None:
            self.battery(battery)
        tick = att.header.tick
        mi, hv, bg = cfg.mission, cfg.hover, cfg.battery
        g = cfg.gravity
        h = self.height
        if h is not None and not self.secs(tick, h.header.tick) <= HEIGHT_STALE_S:
            h = None
        h_est = h.height if h is not None else 0.0
        flow_age = math.inf if self.height is None else self.secs(tick, self.height.last_flow_tick)

        # ---- commander
        airborne_phase = sp.phase in (TAKE_OFF, HOVER)
        low = sp.battery_v > 0.0 and sp.battery_v < bg["land_v"]
        if not (low and airborne_phase):
            sp.low_battery_tick = 0
        elif sp.low_battery_tick == 0:
            sp.low_battery_tick = max(tick, 1)
        low_for = self.secs(tick, sp.low_battery_tick) if sp.low_battery_tick > 0 else 0.0
        t_phase = self.secs(tick, sp.phase_tick)
        ph = sp.phase
        if ph == WAIT_CAL and att.valid == 1:
            sp.yaw = att.euler[2]
            if h is not None:
                sp.position[0], sp.position[1] = h.position[0], h.position[1]
            else:
                sp.position[0], sp.position[1] = 0.0, 0.0
            sp.target[0] = sp.position[0]
            sp.target[1] = sp.position[1]
            if mi["start"] == "commanded":
                sp.mode = MODE_COMMANDED
                self.enter(IDLE, tick)
            else:
                self.enter(SPIN_UP, tick)
        elif ph == SPIN_UP and t_phase >= mi["spin_up_s"]:
            self.enter(TAKE_OFF, tick)
        elif ph in (TAKE_OFF, HOVER) and low_for >= bg["land_after_s"]:
            sp.land_reason = LAND_LOW_BATTERY
            self.land_from(tick, h_est)
        elif ph == HOVER and flow_age >= hv["flow_land_s"]:
            sp.land_reason = LAND_FLOW_LOST
            self.land_from(tick, h_est)
        elif ph == TAKE_OFF and t_phase >= self.takeoff_s():
            self.enter(HOVER, tick)
        elif (ph == HOVER and sp.mode == MODE_MISSION and sp.mission_len == 0
              and t_phase >= mi["hover_s"]):
            self.enter(LAND, tick)
        elif ph == HOVER and sp.mode == MODE_MISSION and self.mission_flown():
            self.enter(LAND, tick)
        elif ph == LAND and sp.height <= 0.0 and h_est < 0.03:
            self.enter(LANDED, tick)
        t_phase = self.secs(tick, sp.phase_tick)
        p = sp.phase
        ff, ffa = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if p == TAKE_OFF:
            top, t_up = sp.target[2], self.takeoff_s()
            r = fmin(t_phase / t_up, 1.0)
            h_des, hdot_des = top * r, (top / t_up if r < 1.0 else 0.0)
        elif p == HOVER:
            est = [h.position[0], h.position[1], h.height] if h is not None else None
            ff, ffa = self.guide(tick, est)
            h_des, hdot_des = sp.height, ff[2]
        elif p == LAND:
            hd = sp.height - mi["land_speed"] * TICK_S
            h_des, hdot_des = fmax(hd, -0.2), (-mi["land_speed"] if hd > -0.2 else 0.0)
        else:
            h_des, hdot_des = 0.0, 0.0
        sp.height = h_des
        sp.armed = 1 if p in (SPIN_UP, TAKE_OFF, HOVER, LAND, ARMED) else 0
        flying = p in (TAKE_OFF, HOVER, LAND)

        # scripted attitude steps (experiments)
        sp.override_att = 0
        if p == HOVER and self.hover_tick is not None:
            t = self.secs(tick, self.hover_tick)
            for s in mi["attitude_steps"]:
                if t >= s[0] and t < s[0] + mi["step_hold_s"]:
                    sp.override_att = 1
                    sp.attitude[0], sp.attitude[1] = math.radians(s[1]), math.radians(s[2])

        # ---- hover outer loop
        roll, pitch, yaw = att.euler[0], att.euler[1], att.euler[2]
        acc = [0.0, 0.0, 0.0]
        if flying:
            if h is not None:
                he = h
                e = h_des - he.height
                wn = hv["height_omega_n"]
                pd = wn * wn * e + 2.0 * hv["height_zeta"] * wn * (hdot_des - he.vz)
                unclamped = pd + sp.alt_integral
                pushing = ((unclamped >= hv["max_accel_z"] and e > 0.0)
                           or (unclamped <= -hv["max_accel_z"] and e < 0.0))
                if hv["height_ki"] > 0.0 and not pushing:
                    lo, hi = self.trim
                    sp.alt_integral = clamp(sp.alt_integral + hv["height_ki"] * e * TICK_S, lo, hi)
                acc[2] = pd + sp.alt_integral + ffa[2]
                flow_held = p in (HOVER, LAND) and flow_age > hv["flow_hold_s"]
                if he.height > 0.08 and flow_held:
                    acc[0] = -sp.pos_integral[0]
                    acc[1] = -sp.pos_integral[1]
                elif he.height > 0.08:
                    s, c = math.sin(yaw), math.cos(yaw)
                    vd = [c * ff[0] + s * ff[1], -s * ff[0] + c * ff[1]]
                    a = [
                        -(he.v_body[0] - vd[0]) / hv["tau_velocity"],
                        -(he.v_body[1] - vd[1]) / hv["tau_velocity"],
                    ]
                    if hv["position_hold"]:
                        ew = [he.position[0] - sp.position[0], he.position[1] - sp.position[1]]
                        eb = [c * ew[0] + s * ew[1], -s * ew[0] + c * ew[1]]
                        kp = 1.0 / (hv["tau_velocity"] * hv["tau_position"])
                        ki = kp / hv["tau_position"]
                        fresh_tick = height is not None and ff == [0.0, 0.0, 0.0]
                        for i in range(2):
                            if fresh_tick and p == HOVER:
                                dt = HEIGHT_DIVIDER * TICK_S
                                sp.pos_integral[i] = clamp(
                                    sp.pos_integral[i] + ki * eb[i] * dt,
                                    -POS_INTEGRAL_MAX, POS_INTEGRAL_MAX)
                            a[i] -= kp * eb[i] + sp.pos_integral[i]
                    acc[0] = a[0]
                    acc[1] = a[1]
            else:
                acc[2] = sp.alt_integral
            acc[2] = clamp(acc[2], -hv["max_accel_z"], hv["max_accel_z"])
        max_tilt = math.radians(cfg.max_tilt_deg)
        euler_des = [
            clamp(-acc[1] / g, -max_tilt, max_tilt),
            clamp(acc[0] / g, -max_tilt, max_tilt),
            sp.yaw,
        ]
        if sp.override_att == 1:
            euler_des[0] = sp.attitude[0]
            euler_des[1] = sp.attitude[1]
        tilt_cos = fmax(math.cos(roll) * math.cos(pitch), 0.7)
        thrust = cfg.mass * (g + acc[2]) / tilt_cos if flying else 0.0

        # ---- cascaded attitude loop, less the torque trim while flying
        w = [att.rates[0], att.rates[1], att.rates[2]]
        rates_des = [0.0, 0.0, 0.0]
        alpha = [0.0, 0.0, 0.0]
        lag = 1.0 - math.exp(-TICK_S / cfg.motor_tau)
        for i in range(3):
            if i == 2:
                err = wrap(euler_des[i] - att.euler[i])
            else:
                err = euler_des[i] - att.euler[i]
            rates_des[i] = err / cfg.tau_angle[i]
            t = cfg.torque_trim_s[i]
            if flying and t > 0.0:
                a = TICK_S / t
                sp.trim_rates[i] += a * (w[i] - sp.trim_rates[i])
                sp.trim_applied_lp[i] += a * (sp.trim_applied[i] - sp.trim_applied_lp[i])
                lim = self.torque_trim[i]
                sp.torque_trim[i] = clamp((w[i] - sp.trim_rates[i]) / t - sp.trim_applied_lp[i],
                                          -lim, lim)
            else:
                sp.trim_rates[i], sp.trim_applied[i], sp.trim_applied_lp[i] = w[i], 0.0, 0.0
                sp.torque_trim[i] = 0.0
            alpha[i] = (rates_des[i] - w[i]) / cfg.tau_rate[i] - sp.torque_trim[i]
            sp.trim_applied[i] += lag * (alpha[i] - sp.trim_applied[i])
        j = cfg.inertia
        jw = [j[0] * w[0], j[1] * w[1], j[2] * w[2]]
        cross = [
            w[1] * jw[2] - w[2] * jw[1],
            w[2] * jw[0] - w[0] * jw[2],
            w[0] * jw[1] - w[1] * jw[0],
        ]
        moments = [j[i] * alpha[i] + cross[i] for i in range(3)] if flying else [0.0, 0.0, 0.0]

        sp.header = att.header
        out_sp = m.Setpoint.from_buffer_copy(sp)
        cmd = m.AttitudeCmd()
        cmd.header = att.header
        put(cmd.euler, euler_des)
        put(cmd.rates, rates_des)
        put(cmd.accel, acc)
        cmd.thrust = thrust
        tm = m.ThrustMoments()
        tm.header = att.header
        tm.thrust = thrust
        put(tm.moments, moments)
        tm.armed = sp.armed
        tm.phase = p
        self.last = (out_sp, cmd, tm)
        return self.last


# ---- the stage (services/stages/src/logic.rs's Controller)


def fresh(config):
    return Controller(config)


def resume(config, last, joined):
    c = Controller(config)
    c.sp = m.Setpoint.from_buffer_copy(last)
    h = joined.get("quad/height")
    c.height = m.HeightEst.from_buffer_copy(h) if h is not None else None
    if last.phase == HOVER:
        c.hover_tick = last.phase_tick
    c.reason = last.land_reason
    return c


def step(c, att, joined):
    return c.step(att, joined["quad/height"], joined["quad/battery"])


def reject(c, att, _joined):
    """A poisoned estimate: the last outputs, with its header."""
    return stage.held_outputs(c.last, att.header, [m.Setpoint, m.AttitudeCmd, m.ThrustMoments])


def command(c, cmd, tick):
    return c.command(cmd, tick)


def can_start(j, a, joined):
    """A shadow starts from the old instance's output of tick `j` when the old instance's last
    height at `j` is at hand too (the sample of the last tick <= j on which one was due)."""
    due = j - j % HEIGHT_DIVIDER
    h, b = joined["quad/height"], joined["quad/battery"]
    return (bool(a) and a[0].header.tick <= j + 1
            and bool(h) and h[0].header.tick <= j and h[-1].header.tick >= due
            and bool(b) and b[0].header.tick <= j + 1)


def events(c, outs):
    """A landing the commander decided on by itself: announced once (lifecycle event, log)."""
    sp = outs[0]
    if sp.land_reason == c.reason:
        return []
    c.reason = sp.land_reason
    if sp.land_reason == LAND_LOW_BATTERY:
        return [("low_battery", sp.header.tick, f"landing: battery at {sp.battery_v:.2f} V")]
    if sp.land_reason == LAND_FLOW_LOST:
        return [("flow_lost", sp.header.tick, "landing: optical flow lost")]
    return []


if __name__ == "__main__":
    stage.main("controller", fresh, resume, step, reject=reject, command=command, events=events,
               can_start=can_start)
