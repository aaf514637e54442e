#!/usr/bin/env python3
"""MAVSDK (the native `mavsdk==4.1.0` binding), a real third-party MAVLink client, flies the
simulated drone.

Run by sim/tests/mavlink_mavsdk.rs:

    mavsdk_drone.py GTA_SIM_BINARY px4|ardupilot

It starts `gta-sim serve --scene empty --mavlink udp:127.0.0.1:PORT` on a free port, connects
MAVSDK with `udpin://127.0.0.1:PORT` as a companion computer, arms, flies offboard (PX4-like
OFFBOARD; ArduPilot-like: MAVSDK's own GUIDED mapping) to 1.5 m and 3 m north with NED
position setpoints, lands, waits for the auto-disarm, stops the simulator with SIGINT and
checks MAVSDK's telemetry against the simulator's true trajectory (its run report).
Exits non-zero with a message on any failure.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, PositionNedYaw
from mavsdk.plugins.telemetry import Telemetry

SPEED = "4"
PATIENCE_S = 40.0


def fail(msg):
    print(f"FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def wait(what, done):
    t0 = time.monotonic()
    while not done():
        if time.monotonic() - t0 > PATIENCE_S:
            fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def main():
    if len(sys.argv) != 3 or sys.argv[2] not in ("px4", "ardupilot"):
        fail("usage: mavsdk_drone.py GTA_SIM_BINARY px4|ardupilot")
    sim_binary, autopilot = sys.argv[1], sys.argv[2]
    port = free_port()
    report_path = os.path.join(
        tempfile.gettempdir(), f"gta-sim-mavsdk-{autopilot}-{os.getpid()}.json"
    )
    proc = subprocess.Popen(
        [
            sim_binary, "serve", "--scene", "empty", "--vehicle", "drone",
            "--autopilot", autopilot,
            "--mavlink", f"udp:127.0.0.1:{port}", "--mavlink-listen", "udp:127.0.0.1:0",
            "--speed", SPEED, "--duration-s", "600", "--report", report_path,
        ],
        stdout=subprocess.DEVNULL,
    )
    try:
        t0 = time.monotonic()
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = mavsdk.first_autopilot(PATIENCE_S)
        if system is None:
            fail("MAVSDK found no autopilot")
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

        def ned():
            return telemetry.position_velocity_ned()

        def near(n, e, d, tol=0.1):
            p = ned()
            pos, vel = p.position, p.velocity
            dist = ((pos.north_m - n) ** 2 + (pos.east_m - e) ** 2 + (pos.down_m - d) ** 2) ** 0.5
            speed = (vel.north_m_s ** 2 + vel.east_m_s ** 2 + vel.down_m_s ** 2) ** 0.5
            return dist < tol and speed < 0.2

        if autopilot == "ardupilot":
            # ArduPilot streams telemetry only once rates are requested.
            telemetry.set_rate_position_velocity_ned(10.0)
            telemetry.set_rate_in_air(5.0)
        wait("a position", lambda: abs(ned().position.down_m) < 0.05)
        time.sleep(0.5)  # the estimator needs 0.5 s of simulation time
        offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.5, 0.0))
        if autopilot == "ardupilot":
            # GUIDED first (MAVSDK's offboard mode for ArduPilot), then arm, take off.
            offboard.start()
            action.set_takeoff_altitude(1.5)
            action.arm()
            action.takeoff()
        else:
            action.arm()
            offboard.start()
        wait("hover at 1.5 m", lambda: near(0.0, 0.0, -1.5))
        if not telemetry.armed() or not telemetry.in_air():
            fail("MAVSDK does not see the drone armed and in the air")
        offboard.set_position_ned(PositionNedYaw(3.0, 0.0, -1.5, 0.0))
        wait("3 m north", lambda: near(3.0, 0.0, -1.5))
        action.land()
        wait("touchdown and disarm", lambda: not telemetry.armed() and not telemetry.in_air())
        seen = ned().position
        proc.send_signal(signal.SIGINT)
        if proc.wait(timeout=PATIENCE_S) != 0:
            fail("gta-sim serve did not exit cleanly on SIGINT")
        with open(report_path) as f:
            report = json.load(f)
        traj = report["trajectory"]
        last = traj[-1]["ned"]
        top = max(-s["ned"][2] for s in traj)
        if abs(last[0] - 3.0) > 0.3 or abs(last[1]) > 0.3 or abs(last[2]) > 0.1:
            fail(f"true landing point {last}, expected 3 m north on the ground")
        if abs(top - 1.5) > 0.3:
            fail(f"true highest altitude {top}, expected 1.5")
        if abs(seen.north_m - last[0]) > 0.05 or abs(seen.east_m - last[1]) > 0.05:
            fail(f"MAVSDK saw {seen.north_m, seen.east_m}, truth {last}")
        print(
            f"mavsdk {autopilot}: landed at NED {last[0]:.3f} {last[1]:.3f} {last[2]:.3f} after "
            f"climbing to {top:.3f} m; {report['sim_s']:.1f} s simulated in "
            f"{time.monotonic() - t0:.1f} s"
        )
    except Exception as err:  # MAVSDK raises ActionError / OffboardError on refusals
        fail(f"{type(err).__name__}: {err}")
    finally:
        if proc.poll() is None:
            proc.kill()
        if os.path.exists(report_path):
            os.remove(report_path)


if __name__ == "__main__":
    main()
