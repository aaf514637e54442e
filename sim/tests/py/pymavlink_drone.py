#!/usr/bin/env python3
"""pymavlink, a real third-party MAVLink peer, flies the simulated drone.

Run by sim/tests/mavlink_pymavlink.rs:

    pymavlink_drone.py GTA_SIM_BINARY px4|ardupilot

It listens on a free UDP port on 127.0.0.1 (`udpin:`, as a companion computer listens for
PX4 SITL), starts `gta-sim serve --scene empty --mavlink udp:127.0.0.1:PORT`, arms, takes
off to 1.5 m, flies 3 m north with position setpoints (OFFBOARD on PX4-like, GUIDED on
ArduPilot-like), lands, waits for the auto-disarm, stops the simulator with SIGINT and checks
the positions pymavlink saw against the simulator's true trajectory (its run report).
Exits non-zero with a message on any failure.
"""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

SPEED = "4"
PATIENCE_S = 40.0
POS_ONLY = (
    0b0000_1101_1111_1000  # ignore velocity, acceleration and yaw rate; use x, y, z, yaw
)


def fail(msg):
    print(f"FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


class Peer:
    def __init__(self, sim_binary, autopilot):
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", source_system=255, source_component=190
        )
        port = self.conn.port.getsockname()[1]
        self.report = os.path.join(
            tempfile.gettempdir(), f"gta-sim-pymavlink-{autopilot}-{os.getpid()}.json"
        )
        if os.path.exists(self.report):
            os.remove(self.report)
        self.proc = subprocess.Popen(
            [
                sim_binary, "serve", "--scene", "empty", "--vehicle", "drone",
                "--autopilot", autopilot,
                "--mavlink", f"udp:127.0.0.1:{port}",
                "--mavlink-listen", "udp:127.0.0.1:0",
                "--speed", SPEED, "--duration-s", "600", "--report", self.report,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        self.latest = {}
        self.acks = []
        self.texts = []

    def pump(self):
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            self.latest[kind] = msg
            if kind == "COMMAND_ACK":
                self.acks.append((msg.command, msg.result))
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)

    def until(self, what, done, each=None, period_s=0.02):
        t0 = time.monotonic()
        last = 0.0
        while True:
            self.pump()
            if done():
                return
            now = time.monotonic()
            if each is not None and now - last >= period_s:
                last = now
                each()
            if now - t0 > PATIENCE_S:
                fail(f"timed out waiting for {what}; status texts {self.texts}")
            time.sleep(0.001)

    def command(self, command, params, each=None):
        self.acks.clear()
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        self.until(
            f"the ack of command {command}",
            lambda: any(c == command for c, _ in self.acks),
            each,
        )
        return next(r for c, r in self.acks if c == command)

    def setpoint(self, north, east, down):
        self.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
            north, east, down, 0, 0, 0, 0, 0, 0, 0.0, 0.0,
        )

    def local(self):
        return self.latest.get("LOCAL_POSITION_NED")

    def near(self, north, east, down, tol=0.1):
        p = self.local()
        if p is None:
            return False
        d = ((p.x - north) ** 2 + (p.y - east) ** 2 + (p.z - down) ** 2) ** 0.5
        v = (p.vx ** 2 + p.vy ** 2 + p.vz ** 2) ** 0.5
        return d < tol and v < 0.2

    def landed_and_disarmed(self):
        ext = self.latest.get("EXTENDED_SYS_STATE")
        return (
            ext is not None
            and ext.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND
            and not self.conn.motors_armed()
        )

    def stop(self):
        self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(timeout=PATIENCE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            fail("gta-sim serve did not exit on SIGINT")
        if code != 0:
            fail(f"gta-sim serve exited with {code}")
        with open(self.report) as f:
            report = json.load(f)
        os.remove(self.report)
        return report


def check_truth(report, seen, altitude):
    traj = report["trajectory"]
    if len(traj) < 50:
        fail(f"only {len(traj)} truth samples")
    last = traj[-1]["ned"]
    top = max(-s["ned"][2] for s in traj)
    if abs(last[0] - 3.0) > 0.3 or abs(last[1]) > 0.3 or abs(last[2]) > 0.1:
        fail(f"true landing point {last}, expected 3 m north on the ground")
    if abs(top - altitude) > 0.3:
        fail(f"true highest altitude {top}, expected {altitude}")
    if abs(seen.x - last[0]) > 0.05 or abs(seen.y - last[1]) > 0.05:
        fail(f"pymavlink saw {seen.x, seen.y}, truth {last}")
    if report["collisions"] != 0:
        fail(f"{report['collisions']} collisions in an empty scene")
    return last, top


def fly_px4(peer):
    hb = peer.conn.wait_heartbeat(timeout=PATIENCE_S)
    if hb is None or hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_PX4:
        fail(f"no PX4 heartbeat: {hb}")
    peer.until("LOCAL_POSITION_NED after 1 s",
               lambda: peer.local() is not None and peer.local().time_boot_ms > 1000)
    if "ODOMETRY" not in peer.latest:
        peer.until("ODOMETRY", lambda: "ODOMETRY" in peer.latest)
    hover = lambda: peer.setpoint(0.0, 0.0, -1.5)  # noqa: E731
    for _ in range(10):
        hover()
        time.sleep(0.02)
    base, main, sub = mavutil.px4_map["OFFBOARD"]
    r = peer.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, [base, main, sub], hover)
    if r != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"OFFBOARD refused ({r}): {peer.texts}")
    r = peer.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1], hover)
    if r != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"arming refused ({r}): {peer.texts}")
    peer.until("hover at 1.5 m", lambda: peer.near(0.0, 0.0, -1.5), hover)
    if peer.conn.flightmode != "OFFBOARD":
        fail(f"pymavlink reads the mode as {peer.conn.flightmode}")
    go = lambda: peer.setpoint(3.0, 0.0, -1.5)  # noqa: E731
    peer.until("3 m north", lambda: peer.near(3.0, 0.0, -1.5), go)
    r = peer.command(mavutil.mavlink.MAV_CMD_NAV_LAND, [], go)
    if r != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"land refused ({r}): {peer.texts}")
    peer.until("touchdown and disarm", peer.landed_and_disarmed)


def fly_ardupilot(peer):
    hb = peer.conn.wait_heartbeat(timeout=PATIENCE_S)
    if hb is None or hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        fail(f"no ArduPilot heartbeat: {hb}")
    peer.conn.mav.request_data_stream_send(1, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)
    peer.until("LOCAL_POSITION_NED after 1 s",
               lambda: peer.local() is not None and peer.local().time_boot_ms > 1000)
    peer.conn.set_mode("GUIDED")  # pymavlink's own ArduPilot mode table
    peer.until("GUIDED", lambda: peer.conn.flightmode == "GUIDED")
    r = peer.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    if r != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"arming refused ({r}): {peer.texts}")
    r = peer.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, 1.5])
    if r != mavutil.mavlink.MAV_RESULT_ACCEPTED:
        fail(f"takeoff refused ({r}): {peer.texts}")
    peer.until("1.5 m", lambda: peer.near(0.0, 0.0, -1.5))
    go = lambda: peer.setpoint(3.0, 0.0, -1.5)  # noqa: E731
    peer.until("3 m north", lambda: peer.near(3.0, 0.0, -1.5), go, period_s=0.5)
    peer.conn.set_mode("LAND")
    peer.until("touchdown and disarm", peer.landed_and_disarmed)


def main():
    if len(sys.argv) != 3 or sys.argv[2] not in ("px4", "ardupilot"):
        fail("usage: pymavlink_drone.py GTA_SIM_BINARY px4|ardupilot")
    sim_binary, autopilot = sys.argv[1], sys.argv[2]
    peer = Peer(sim_binary, autopilot)
    try:
        t0 = time.monotonic()
        (fly_px4 if autopilot == "px4" else fly_ardupilot)(peer)
        seen = peer.local()
        report = peer.stop()
        last, top = check_truth(report, seen, 1.5)
        print(
            f"pymavlink {autopilot}: landed at NED {last[0]:.3f} {last[1]:.3f} {last[2]:.3f} "
            f"after climbing to {top:.3f} m; {report['sim_s']:.1f} s simulated in "
            f"{time.monotonic() - t0:.1f} s"
        )
    finally:
        if peer.proc.poll() is None:
            peer.proc.kill()


if __name__ == "__main__":
    main()
