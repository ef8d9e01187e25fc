"""A ground station on the MAVLink bridge of a running pipeline, with pymavlink.

Usage:
  ground_station.py fly PORT PIPELINE FLIGHTCTL
      heartbeat and telemetry, the requested messages, the whole parameter list, a parameter
      set through a hot swap (checked in `flightctl status`) and a refused one, arm, take-off,
      a position target flown to, bad input (malformed frames, an unknown command, a target
      outside the flight area, a stranger's command, a 1 kHz command flood) and landing.
  ground_station.py protocol PORT
      on the ground: PING, SET_MESSAGE_INTERVAL, COMMAND_INT (an unsupported one, a refused
      take-off that names its value and the fence once), DO_SET_MODE refusals, GPS_RAW_INT,
      and the mission protocol: an upload, its download, an unsupported item refused at
      upload, an upload interrupted halfway (the previous mission stays), a clear.
  ground_station.py signing PORT KEY_HEX_FILE
      with signing on: unsigned and wrongly signed commands get no answer, signed ones do.

The bridge sends to udpout:127.0.0.1:PORT; this listens there. Progress goes to stderr; stdout
is one JSON object of what was measured. Exits non-zero, naming the check, when one fails.
"""

import json
import os
import socket
import subprocess
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
ORIGIN_ALT = 488.0  # gains.toml [mavlink] origin altitude
result = {}
received = set()  # every message type that came in
texts = []  # every STATUSTEXT that came in


def log(*a):
    print("ground_station:", *a, file=sys.stderr, flush=True)


def fail(what):
    log("FAILED:", what)
    print(json.dumps(result))
    sys.exit(1)


def check(ok, what):
    if not ok:
        fail(what)


def connect(port, **signing):
    c = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="common"
    )
    hb = c.wait_heartbeat(timeout=30)
    check(hb is not None, "a heartbeat within 30 s")
    return c, hb


def recv(c, types, timeout, cond=lambda m: True):
    """The first message of `types` within `timeout` s that satisfies `cond`."""
    end = time.time() + timeout
    while time.time() < end:
        want = types if isinstance(types, list) else [types]
        m = c.recv_match(type=want + ["STATUSTEXT"], blocking=True,
                         timeout=max(0.01, end - time.time()))
        if m is not None and m.get_type() == "STATUSTEXT":
            texts.append(m.text)
            if "STATUSTEXT" not in want:
                continue
        if m is not None:
            received.add("PROTOCOL_VERSION" if m.get_type() == "UNKNOWN_300" else m.get_type())
            if cond(m):
                return m
    return None


def command(c, cmd, p1=0.0, p7=0.0, timeout=8.0, p2=0.0):
    c.mav.command_long_send(c.target_system, 1, cmd, 0, p1, p2, 0, 0, 0, 0, p7)
    a = recv(c, "COMMAND_ACK", timeout, lambda m: m.command == cmd)
    return None if a is None else a.result


def local(c, timeout=2.0):
    return recv(c, "LOCAL_POSITION_NED", timeout)


def fly(port, pipeline, flightctl):
    c, hb = connect(port)
    check(hb.type == M.MAV_TYPE_QUADROTOR, f"a quadrotor, not type {hb.type}")
    src = (hb.get_srcSystem(), hb.get_srcComponent())
    check(src == (1, 1), f"system 1, component 1: {src}")
    result["heartbeat"] = {"system": src[0], "component": src[1], "type": hb.type}

    # the telemetry a ground station shows, each message within 3 s
    stream = [
        "HEARTBEAT",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "GPS_RAW_INT",
        "MISSION_CURRENT",
        "ATTITUDE",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "DISTANCE_SENSOR",
        "OPTICAL_FLOW_RAD",
    ]
    seen = {}
    end = time.time() + 3.0
    while time.time() < end and len(seen) < len(stream):
        m = c.recv_match(type=stream, blocking=True, timeout=0.5)
        if m is not None:
            seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
            received.add(m.get_type())
    check(set(seen) == set(stream), f"every telemetry message: saw {sorted(seen)}")
    # the messages sent on request
    requested = {}
    for name, msg_id in [("AUTOPILOT_VERSION", 148), ("PROTOCOL_VERSION", 300), ("HOME_POSITION", 242)]:
        c.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0)
        # pymavlink's common dialect no longer has PROTOCOL_VERSION (deprecated in 2025): it
        # arrives as UNKNOWN_300, and its payload is read here (MAVLink 2 drops trailing zeros)
        m = recv(c, [name, f"UNKNOWN_{msg_id}"], 3.0)
        check(m is not None, f"{name} on request")
        if m.get_type() == "UNKNOWN_300":
            raw = bytes(m.get_msgbuf())
            payload = raw[10:10 + raw[1]] + bytes(22)
            version = int.from_bytes(payload[0:2], "little")
            check(version == 200, f"PROTOCOL_VERSION says MAVLink {version}")
        requested[name] = True

    # the whole parameter list
    c.mav.param_request_list_send(1, 1)
    params, count = {}, None
    end = time.time() + 10.0
    while time.time() < end and (count is None or len(params) < count):
        m = recv(c, "PARAM_VALUE", 1.0)
        if m is not None:
            count = m.param_count
            params[m.param_index] = (m.param_id, m.param_value)
    check(count is not None and len(params) == count, f"all {count} parameters, got {len(params)}")
    by_id = {pid: v for pid, v in params.values()}
    check("HOV_TAU_VELOCITY" in by_id, "HOV_TAU_VELOCITY listed")
    c.mav.param_request_read_send(1, 1, b"HOV_TAU_VELOCITY", -1)
    m = recv(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "HOV_TAU_VELOCITY")
    check(m is not None and abs(m.param_value - by_id["HOV_TAU_VELOCITY"]) < 1e-6, "read by id")
    result["parameters"] = count
    old = m.param_value

    # a set hot-swaps the controller, then the value comes back
    t0 = time.time()
    c.mav.param_set_send(1, 1, b"HOV_TAU_VELOCITY", 0.8, M.MAV_PARAM_TYPE_REAL32)
    m = recv(c, "PARAM_VALUE", 45.0, lambda m: m.param_id == "HOV_TAU_VELOCITY")
    check(m is not None and abs(m.param_value - 0.8) < 1e-6, f"set to 0.8 (was {old}): {m}")
    result["param_set_s"] = round(time.time() - t0, 2)
    status = subprocess.run(
        [flightctl, "status", "--pipeline", pipeline], capture_output=True, text=True, timeout=10
    ).stdout
    check("swapped controller" in status and "hover.tau_velocity=0.8" in status,
          f"flightctl status shows the swap:\n{status}")
    result["status_line"] = [l for l in status.splitlines() if l.startswith("swapped")][-1]
    # a value the configuration refuses is answered with the old one
    c.mav.param_set_send(1, 1, b"HOV_TAU_VELOCITY", -1.0, M.MAV_PARAM_TYPE_REAL32)
    m = recv(c, "PARAM_VALUE", 5.0, lambda m: m.param_id == "HOV_TAU_VELOCITY")
    check(m is not None and abs(m.param_value - 0.8) < 1e-6, f"refused set answered with 0.8: {m}")

    # on the ground until calibrated: then arm and take off
    end = time.time() + 30.0
    while True:
        r = command(c, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if r == M.MAV_RESULT_ACCEPTED:
            break
        check(r == M.MAV_RESULT_DENIED and time.time() < end, f"arm: result {r}")
        time.sleep(0.3)
    r = command(c, M.MAV_CMD_NAV_TAKEOFF, p7=ORIGIN_ALT + 0.8)
    check(r == M.MAV_RESULT_ACCEPTED, f"take-off accepted, result {r}")
    m = recv(c, "LOCAL_POSITION_NED", 20.0, lambda m: abs(m.z + 0.8) < 0.1)
    check(m is not None, "up at 0.8 m within 20 s")
    time.sleep(2.0)

    # bad input, while it hovers
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frame = c.mav.command_long_encode(1, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    good = frame.pack(c.mav)
    vehicle = next(iter(c.clients))  # the bridge's address, where its frames come from
    stranger.sendto(good, vehicle)  # not the ground station: refused
    check(recv(c, "COMMAND_ACK", 1.0, lambda m: m.command == M.MAV_CMD_NAV_LAND) is None,
          "a stranger's land command answered")
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for junk in [b"\x00" * 40, b"\xfd\x09\x00\x00\x00garbage", bytes(bad_crc), good[: len(good) // 2],
                 os.urandom(300), b"\xfe" * 263]:
        c.write(junk)
    r = command(c, 31337, 1.0)  # no such command
    check(r == M.MAV_RESULT_UNSUPPORTED, f"an unknown command is NACKed: {r}")
    result["unknown_command_result"] = "MAV_RESULT_UNSUPPORTED"
    # a target outside the flight area: refused, and the vehicle stays
    before = local(c)
    for _ in range(5):
        c.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, 5.0, 0.0, -0.8, 0, 0, 0, 0, 0, 0, 0, 0)
        time.sleep(0.1)
    t = recv(c, "STATUSTEXT", 3.0, lambda m: "refused" in m.text)
    check(t is not None, "a STATUSTEXT refusing the target outside the flight area")
    result["outside_target"] = t.text
    time.sleep(1.0)
    after = local(c)
    check(abs(after.x - before.x) < 0.15, f"stayed: x {before.x:.2f} -> {after.x:.2f}")

    # a flood of commands at 1 kHz for 2 s: the control loop's rate does not change
    def tick():
        s = subprocess.run([flightctl, "status", "--json", "--pipeline", pipeline],
                           capture_output=True, text=True, timeout=10).stdout
        return json.loads(s)["tick"], time.time()

    k0, w0 = tick()
    time.sleep(2.0)
    k1, w1 = tick()
    quiet_hz = (k1 - k0) / (w1 - w0)
    n, t_end = 0, time.time() + 2.0
    k0, w0 = tick()
    while time.time() < t_end:
        c.mav.command_long_send(1, 1, M.MAV_CMD_NAV_LOITER_UNLIM if n % 2 else 31337,
                                0, 0, 0, 0, 0, 0, 0, 0)
        n += 1
        time.sleep(0.001)
        while c.recv_match(blocking=False) is not None:
            pass
    k1, w1 = tick()
    flood_hz = (k1 - k0) / (w1 - w0)
    result["flood"] = {"commands": n, "seconds": 2.0, "tick_hz_quiet": round(quiet_hz, 1),
                       "tick_hz_flood": round(flood_hz, 1)}
    log("flood", result["flood"])
    check(n >= 1000, f"the flood sent {n} commands")
    check(abs(flood_hz - quiet_hz) < 0.05 * quiet_hz, f"tick rate {quiet_hz:.1f} -> {flood_hz:.1f} Hz")
    check(recv(c, "HEARTBEAT", 3.0) is not None, "heartbeats after the flood")

    # a position target, streamed at 10 Hz: LOCAL_POSITION_NED converges on it
    target = (0.5, 0.3, -0.8)  # 0.5 m north, 0.3 m east, 0.8 m up
    t0 = time.time()
    err = None
    while time.time() - t0 < 20.0:
        c.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000, *target, 0, 0, 0, 0, 0, 0, 0, 0)
        m = local(c, 0.1)
        if m is not None:
            err = ((m.x - target[0]) ** 2 + (m.y - target[1]) ** 2 + (m.z - target[2]) ** 2) ** 0.5
            if err < 0.08:
                break
        time.sleep(0.1)
    check(err is not None and err < 0.08, f"converged on the target: error {err}")
    result["target_error_m"] = round(err, 3)
    result["target_s"] = round(time.time() - t0, 1)
    # the stream stops: hold
    t = recv(c, "STATUSTEXT", 3.0, lambda m: "holding" in m.text)
    check(t is not None, "a hold when the setpoint stream stopped")
    result["stream_stop"] = t.text

    # land
    r = command(c, M.MAV_CMD_NAV_LAND)
    check(r == M.MAV_RESULT_ACCEPTED, f"land accepted: {r}")
    m = recv(c, "EXTENDED_SYS_STATE", 5.0, lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING)
    check(m is not None, "landing")
    result["messages"] = sorted(received)
    # down: on the ground, or the run is over (a commanded run ends after its landing)
    t0 = time.time()
    while time.time() - t0 < 30.0:
        m = recv(c, ["EXTENDED_SYS_STATE", "HEARTBEAT"], 3.0)
        if m is None or (m.get_type() == "EXTENDED_SYS_STATE"
                         and m.landed_state == M.MAV_LANDED_STATE_ON_GROUND):
            break
    check(time.time() - t0 < 30.0, "down within 30 s")
    print(json.dumps(result))

def mission_item(seq, command, x=0, y=0, z=0.0, p1=0.0, frame=None):
    if frame is None:
        frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    return (seq, frame, command, 0, 1, p1, 0.0, 0.0, float("nan"), x, y, z)


def upload(c, items, stop_after=None):
    """Uploads `items` (MISSION_ITEM_INT fields after the target); the vehicle's MISSION_ACK
    type, or None. With `stop_after`, answers no request after that many items."""
    c.mav.mission_count_send(1, 1, len(items), M.MAV_MISSION_TYPE_MISSION)
    sent = 0
    end = time.time() + 15.0
    while time.time() < end:
        m = recv(c, ["MISSION_REQUEST_INT", "MISSION_ACK"], 3.0)
        if m is None:
            return None
        if m.get_type() == "MISSION_ACK":
            return m.type
        if stop_after is not None and sent >= stop_after:
            continue  # silent: the vehicle asks again, then gives up
        c.mav.mission_item_int_send(1, 1, *items[m.seq], M.MAV_MISSION_TYPE_MISSION)
        sent = max(sent, m.seq + 1)
    return None


def download(c):
    c.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    m = recv(c, "MISSION_COUNT", 3.0)
    check(m is not None, "MISSION_COUNT to a download")
    items = []
    for seq in range(m.count):
        c.mav.mission_request_int_send(1, 1, seq, M.MAV_MISSION_TYPE_MISSION)
        i = recv(c, "MISSION_ITEM_INT", 3.0, lambda i: i.seq == seq)
        check(i is not None, f"item {seq} downloaded")
        items.append((i.seq, i.frame, i.command, i.x, i.y, round(i.z, 4), i.param1))
    c.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
    return items


def protocol(port):
    c, hb = connect(port)
    check(hb.autopilot == M.MAV_AUTOPILOT_PX4, f"PX4's mode layout: autopilot {hb.autopilot}")
    # PING: answered to its sender
    c.mav.ping_send(123456, 7, 0, 0)
    m = recv(c, "PING", 3.0, lambda m: m.seq == 7)
    check(m is not None and m.time_usec == 123456 and m.target_system == 255
          and m.target_component == 190, f"PING answered to its sender: {m}")
    # a COMMAND_ACK is addressed to the sender
    r = recv_ack = None
    c.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 24, 0, 0, 0, 0, 0, 0)
    recv_ack = recv(c, "COMMAND_ACK", 3.0, lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE)
    check(recv_ack is not None and recv_ack.target_system == 255 and recv_ack.target_component == 190,
          f"COMMAND_ACK addressed to the sender: {recv_ack}")
    g = recv(c, "GPS_RAW_INT", 3.0)
    check(g is not None and g.fix_type == M.GPS_FIX_TYPE_NO_GPS, f"GPS_RAW_INT without GPS: {g}")
    # SET_MESSAGE_INTERVAL: GPS_RAW_INT at 5 Hz, counted over 2 s
    r = command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, 24, p2=200000)
    check(r == M.MAV_RESULT_ACCEPTED, f"SET_MESSAGE_INTERVAL accepted: {r}")
    n, end = 0, time.time() + 2.0
    while time.time() < end:
        if recv(c, "GPS_RAW_INT", end - time.time()) is not None:
            n += 1
    check(8 <= n <= 12, f"GPS_RAW_INT at 5 Hz: {n} in 2 s")
    result["gps_raw_int_in_2s_at_5hz"] = n
    check(command(c, M.MAV_CMD_SET_MESSAGE_INTERVAL, 24, p2=0) == M.MAV_RESULT_ACCEPTED,
          "interval back to the default")
    # COMMAND_INT: an unsupported command, a take-off beyond the fence (its value, the fence once)
    c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_FLIGHTTERMINATION, 0, 0,
                           1, 0, 0, 0, 0, 0, 0)
    a = recv(c, "COMMAND_ACK", 3.0, lambda m: m.command == M.MAV_CMD_DO_FLIGHTTERMINATION)
    check(a is not None and a.result == M.MAV_RESULT_UNSUPPORTED, f"COMMAND_INT unsupported: {a}")
    c.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_TAKEOFF, 0, 0,
                           0, 0, 0, float("nan"), 0, 0, 2.5)
    a = recv(c, "COMMAND_ACK", 8.0, lambda m: m.command == M.MAV_CMD_NAV_TAKEOFF)
    check(a is not None and a.result == M.MAV_RESULT_DENIED, f"take-off to 2.5 m denied: {a}")
    recv(c, "HEARTBEAT", 1.5)
    t = [x for x in texts if x.startswith("takeoff")]
    check(t and "2.50" in t[-1] and t[-1].count("refused") == 1,
          f"the refusal names the value once: {t}")
    result["takeoff_refusal"] = t[-1]
    # offboard needs a flight and a setpoint stream
    r = command(c, M.MAV_CMD_DO_SET_MODE, 1, p2=6)
    check(r == M.MAV_RESULT_DENIED, f"offboard on the ground denied: {r}")

    # the mission protocol
    def wp(seq, n, e, hold=0.5):
        lat = int(round((47.397742 + n / 111_200.0) * 1e7))
        lon = int(round((8.545594 + e / 75_300.0) * 1e7))
        return mission_item(seq, M.MAV_CMD_NAV_WAYPOINT, lat, lon, 0.8, hold)

    first = [wp(0, 0.3, 0.0), wp(1, 0.3, 0.3)]
    r = upload(c, first)
    check(r == M.MAV_MISSION_ACCEPTED, f"a mission uploaded: {r}")
    got = download(c)
    want = [(i[0], i[1], i[2], i[9], i[10], round(i[11], 4), i[5]) for i in first]
    check(got == want, f"downloaded as uploaded: {got} != {want}")
    # an unsupported item: refused at upload, the mission stays
    rtl = mission_item(1, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    r = upload(c, [wp(0, 0.1, 0.1), rtl])
    check(r == M.MAV_MISSION_UNSUPPORTED, f"return-to-launch refused at upload: {r}")
    # a waypoint outside the flight area: refused
    r = upload(c, [wp(0, 5.0, 0.0)])
    check(r == M.MAV_MISSION_DENIED, f"a waypoint outside the flight area refused: {r}")
    # interrupted halfway: the vehicle asks again, then gives up; the mission stays
    t0 = time.time()
    r = upload(c, [wp(0, -0.3, 0.0), wp(1, -0.3, -0.3), wp(2, 0.0, -0.3)], stop_after=1)
    result["interrupted_upload"] = {"ack": r, "seconds": round(time.time() - t0, 1)}
    check(r == M.MAV_MISSION_OPERATION_CANCELLED, f"an interrupted upload cancelled: {r}")
    check(download(c) == want, "the previous mission intact after the interrupted upload")
    # geofence and rally points: none
    c.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_FENCE)
    m = recv(c, "MISSION_COUNT", 3.0)
    check(m is not None and m.count == 0, f"no geofence: {m}")
    # starting it on the ground: denied
    r = command(c, M.MAV_CMD_MISSION_START, 0)
    check(r == M.MAV_RESULT_DENIED, f"a mission started on the ground denied: {r}")
    result["mission_protocol"] = "ok"
    print(json.dumps(result))


def signing(port, key_file):
    key = bytes.fromhex(open(key_file).read().strip())
    c, _ = connect(port)
    # unsigned: refused (no answer)
    r = command(c, M.MAV_CMD_REQUEST_MESSAGE, 148.0, timeout=2.0)
    check(r is None, f"an unsigned command was answered: {r}")
    # wrongly signed: refused
    c.setup_signing(bytes(32), sign_outgoing=True)
    r = command(c, M.MAV_CMD_REQUEST_MESSAGE, 148.0, timeout=2.0)
    check(r is None, f"a wrongly signed command was answered: {r}")
    # signed with the key: answered (and what comes back is signed with it)
    c.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
    r = command(c, M.MAV_CMD_REQUEST_MESSAGE, 148.0, timeout=3.0)
    check(r == M.MAV_RESULT_ACCEPTED, f"a signed command: {r}")
    m = recv(c, "AUTOPILOT_VERSION", 3.0)
    check(m is not None, "AUTOPILOT_VERSION to a signed request")
    result["signed"] = "accepted"
    print(json.dumps(result))


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "fly":
        fly(int(sys.argv[2]), sys.argv[3], sys.argv[4])
    elif len(sys.argv) == 3 and sys.argv[1] == "protocol":
        protocol(int(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "signing":
        signing(int(sys.argv[2]), sys.argv[3])
    else:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
