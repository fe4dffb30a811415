"""pymavlink as a ground station against the SITL emulating ArduPilot Copter, the vehicle
standing on the floor (`crossroom-sitl serve --autopilot ardupilot --start-on-ground`).

Usage: ardupilot_interop.py PORT. Exits 0 and prints 'OK' lines on success; any failed
check raises. Run by the Rust test `tests/tests/gcs.rs`. Each rule checked is Copter's own
(see the SITL server's module documentation for where in ArduPilot's source it is).
"""
import math
import sys
import time

from peer import check, command, connect, first_of_each, latest, mav, mavutil, named_mode, set_mode, stream, wait_text

m = connect(int(sys.argv[1]))


def height():
    return -latest("LOCAL_POSITION_NED").z


hb = m.wait_heartbeat(timeout=10)
check(hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA, "QUADROTOR / ArduPilot")
check(mavutil.mode_string_v10(hb) == "STABILIZE", f"named STABILIZE at boot: {mavutil.mode_string_v10(hb)}")
check(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED == 0, "disarmed at start")
check(m.recv_match(type="EXTENDED_SYS_STATE", blocking=True, timeout=1.5) is None, "no EXTENDED_SYS_STATE unasked")
check(command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 1e6) == mav.MAV_RESULT_ACCEPTED, "SET_MESSAGE_INTERVAL 245")
es = latest("EXTENDED_SYS_STATE", timeout=3)
check(es.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, "landed state ON_GROUND")
h0 = height()
check(abs(h0 - 0.09) < 0.02, f"standing on its gear: height {h0:.3f} m")

check(set_mode("LAND") == mav.MAV_RESULT_ACCEPTED and named_mode() == "LAND", "set_mode('LAND') by name")
m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
got = first_of_each({
    "COMMAND_ACK": lambda a: a.command == mav.MAV_CMD_COMPONENT_ARM_DISARM,
    "STATUSTEXT": lambda t: "not armable" in t.text,
})
result = got["COMMAND_ACK"].result if got["COMMAND_ACK"] else None
why = got["STATUSTEXT"].text if got["STATUSTEXT"] else None
check(result == mav.MAV_RESULT_FAILED, "arming refused in LAND")
check(why == "Arm: LAND mode not armable", f"says why: {why!r}")
check(command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == mav.MAV_RESULT_FAILED, "takeoff refused disarmed")

check(set_mode("GUIDED") == mav.MAV_RESULT_ACCEPTED and named_mode() == "GUIDED", "set_mode('GUIDED') by name")
check(command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED, "arm accepted in GUIDED")
stream(1.0, vx=0.5, vz=-0.5)
check(abs(height() - h0) < 0.01, "velocity setpoints leave it on the floor")
check(command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == mav.MAV_RESULT_ACCEPTED, "takeoff to 1 m accepted")
deadline = time.time() + 6
states = set()
while time.time() < deadline and height() < h0 + 0.95:
    states.add(latest("EXTENDED_SYS_STATE").landed_state)
    time.sleep(0.1)
h1 = height()
check(abs(h1 - (h0 + 1.0)) < 0.08, f"climbed to 1 m above home: {h1:.2f} m")
check(mav.MAV_LANDED_STATE_TAKEOFF in states, "landed state TAKEOFF during the climb")
time.sleep(0.5)
check(latest("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_IN_AIR, "then IN_AIR")
check(named_mode(wait=0.0) == "GUIDED", "holds in GUIDED after the take-off")
check(command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == mav.MAV_RESULT_FAILED, "no second takeoff in the air")

check(set_mode("LOITER") == mav.MAV_RESULT_ACCEPTED, "set_mode('LOITER')")
a = latest("LOCAL_POSITION_NED")
stream(1.5, vx=0.6)
b = latest("LOCAL_POSITION_NED")
check(abs(b.x - a.x) < 0.1, f"velocity ignored outside GUIDED: dx={b.x - a.x:.2f}")

check(set_mode("GUIDED") == mav.MAV_RESULT_ACCEPTED, "back to GUIDED")
a = latest("LOCAL_POSITION_NED")
stream(2.0, vx=0.6)
b = latest("LOCAL_POSITION_NED")
check(b.x - a.x > 0.6, f"forward in GUIDED moves north: dx={b.x - a.x:.2f}")
# No more setpoints: GUID_TIMEOUT (3 s) stops the vehicle, which stays in GUIDED.
wait_text("guided setpoints timed out", timeout=5)
time.sleep(1.5)
v = latest("LOCAL_POSITION_NED")
check(math.hypot(v.vx, v.vy) < 0.1, f"stopped after GUID_TIMEOUT: {math.hypot(v.vx, v.vy):.2f} m/s")
check(named_mode(wait=0.0) == "GUIDED", "still GUIDED")

check(command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED, "NAV_LAND accepted")
check(named_mode() == "LAND", "NAV_LAND switches to LAND")
wait_text("landed: disarmed", timeout=6)
got = first_of_each({"HEARTBEAT": lambda _: True, "LOCAL_POSITION_NED": lambda _: True})
hb, pos = got["HEARTBEAT"], got["LOCAL_POSITION_NED"]
check(hb is not None and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED == 0, "disarmed at touchdown")
check(pos is not None and abs(-pos.z - h0) < 0.02, f"on the floor again: {-pos.z if pos else float('nan'):.3f} m")
print("OK all")
