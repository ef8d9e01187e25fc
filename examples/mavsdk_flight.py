"""Fly the vehicle with MAVSDK-Python (4.x), as a ground-station program would.

Start a run that waits for commands, with the bridge pointed at this script's port:

    flightctl run --realtime --commanded --duration 180 --mavlink udpout:127.0.0.1:14540
    python examples/mavsdk_flight.py 14540

It connects, waits until the vehicle is armable, sets and reads back a parameter, arms, takes
off to 0.8 m, flies a go-to, flies offboard (a position, then a velocity, started and stopped),
uploads a 4-waypoint mission, downloads it and compares, flies it watching its progress item
by item, lands and waits until the vehicle is down and disarmed. Progress goes to stderr;
stdout is one JSON object of what was seen. Exits non-zero, naming the step, when one fails.
"""

import asyncio
import json
import math
import sys
import time

from mavsdk import MavsdkError
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.component_type import ComponentType
from mavsdk.plugins.mission import MissionItem, MissionPlan
from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

result = {"modes": [], "steps": []}


def log(*a):
    print("mavsdk_flight:", *a, file=sys.stderr, flush=True)


class Failed(Exception):
    pass


def check(ok, what):
    if not ok:
        raise Failed(what)


def step(name):
    log(name)
    result["steps"].append(name)


async def until(what, probe, timeout, period=0.1):
    """Polls the coroutine `probe` until it returns something true; that value."""
    end = time.time() + timeout
    while time.time() < end:
        v = await probe()
        if v:
            return v
        await asyncio.sleep(period)
    raise Failed(f"{what} within {timeout} s")


async def main(port):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        check(system is not None, "an autopilot within 30 s")
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        offboard, mission, param = OffboardAsync(system), MissionAsync(system), ParamAsync(system)

        async def mode():
            m = (await telemetry.flight_mode()).name
            if not result["modes"] or result["modes"][-1] != m:
                result["modes"].append(m)
            return m

        async def position():
            return await telemetry.position_velocity_ned()

        async def near(n, e, d, tol):
            p = (await position()).position
            return math.dist((p.north_m, p.east_m, p.down_m), (n, e, d)) <= tol

        step("connected")
        await until("armable", lambda: _armable(telemetry), 60)
        result["armable"] = True
        await mode()

        step("parameters")
        # a gain's set hot-swaps the stages that read it and is answered after the hand-over
        # (usually within MAVSDK's 3 s); on a loaded machine it can take longer: then the value
        # is read back until the swap is done
        t0 = time.time()
        try:
            await param.set_param_float("HOV_TAU_VELOCITY", 0.3)
        except MavsdkError as e:
            log("set_param_float:", repr(e), "- reading it back")

        async def tau_set():
            v = await param.get_param_float("HOV_TAU_VELOCITY")
            return abs(v - 0.3) < 1e-6 and v

        result["HOV_TAU_VELOCITY"] = await until("HOV_TAU_VELOCITY at 0.3", tau_set, 30, 0.5)
        result["param_set_s"] = round(time.time() - t0, 2)
        check(abs(result["HOV_TAU_VELOCITY"] - 0.3) < 1e-6, "HOV_TAU_VELOCITY read back 0.3")
        await action.set_takeoff_altitude(0.8)
        result["takeoff_altitude"] = await action.get_takeoff_altitude()
        check(abs(result["takeoff_altitude"] - 0.8) < 1e-6, "take-off altitude read back 0.8")

        step("arm and take off")
        await action.arm()
        await until("armed", telemetry.armed, 5)
        await action.takeoff()
        await until("in the air", telemetry.in_air, 10)

        async def at_height():
            await mode()
            p = (await position()).position
            return p.down_m < -0.7 and await mode() == "HOLD"

        await until("0.8 m up, holding", at_height, 20)
        home = await telemetry.home()

        step("goto_location")
        # 0.4 m north, 0.3 m east of home (1 m of latitude is 1/111,200 degree here)
        lat = home.latitude_deg + 0.4 / 111_200.0
        lon = home.longitude_deg + 0.3 / (111_320.0 * math.cos(math.radians(home.latitude_deg)))
        await action.goto_location(lat, lon, home.absolute_altitude_m + 0.8, 0.0)
        await until("at the go-to", lambda: near(0.4, 0.3, -0.8, 0.12), 20)

        step("offboard position")
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -0.8, 0.0))
        await offboard.start()

        async def offboard_at_home():
            return await mode() == "OFFBOARD" and await near(0.0, 0.0, -0.8, 0.12)

        await until("offboard at home", offboard_at_home, 20)
        step("offboard velocity")
        await offboard.set_velocity_ned(VelocityNedYaw(0.2, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.0)
        p = (await position()).position
        result["offboard_velocity_north_m"] = p.north_m
        check(p.north_m > 0.2, f"moved north under a velocity setpoint, at {p.north_m:.2f} m")
        check(await mode() == "OFFBOARD", "still offboard")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.0)
        await offboard.stop()
        await until("holding after offboard", lambda: _is(mode, "HOLD"), 5)

        step("mission upload and download")
        square = [(0.4, 0.4), (0.4, -0.4), (-0.4, -0.4), (-0.4, 0.4)]
        items = []
        for n, e in square:
            items.append(
                MissionItem(
                    latitude_deg=home.latitude_deg + n / 111_200.0,
                    longitude_deg=home.longitude_deg
                    + e / (111_320.0 * math.cos(math.radians(home.latitude_deg))),
                    relative_altitude_m=0.8,
                    is_fly_through=False,
                    acceptance_radius_m=0.1,
                )
            )
        await mission.upload_mission(MissionPlan(items))
        back = (await mission.download_mission()).mission_items
        same = len(back) == len(items) and all(
            abs(a.latitude_deg - b.latitude_deg) < 1e-7
            and abs(a.longitude_deg - b.longitude_deg) < 1e-7
            and abs(a.relative_altitude_m - b.relative_altitude_m) < 1e-4
            and a.is_fly_through == b.is_fly_through
            for a, b in zip(items, back)
        )
        result["downloaded_identical"] = same
        check(same, "the mission downloaded as uploaded")

        step("mission flown")
        await mission.start_mission()
        seen = []

        async def progressed():
            await mode()
            p = await mission.mission_progress()
            if not seen or seen[-1] != p.current:
                seen.append(p.current)
                log("mission item", p.current, "of", p.total)
            return await mission.is_mission_finished()

        await until("the mission finished", progressed, 60, period=0.05)
        result["mission_progress"] = seen
        check("MISSION" in result["modes"], "flight mode MISSION while flying it")

        step("land")
        await action.land()

        async def down_and_disarmed():
            await mode()
            landed = (await telemetry.landed_state()).name
            return landed == "ON_GROUND" and not await telemetry.armed()

        await until("on the ground and disarmed", down_and_disarmed, 30)
        result["landed"] = True


async def _armable(telemetry):
    return (await telemetry.health()).is_armable


async def _is(mode, name):
    return await mode() == name


if __name__ == "__main__":
    try:
        asyncio.run(main(int(sys.argv[1])))
    except Failed as e:
        log("FAILED:", e)
        print(json.dumps(result))
        sys.exit(1)
    except Exception as e:  # a MAVSDK error: which step, and what it said
        log("FAILED:", repr(e))
        result["error"] = repr(e)
        print(json.dumps(result))
        sys.exit(1)
    print(json.dumps(result))
