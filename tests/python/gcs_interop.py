"""A real MAVLink peer against the SITL: pymavlink as a ground station on the GCS port.

Usage: gcs_interop.py PORT. Exits 0 and prints 'OK' lines on success; any failed check
raises. Run by the Rust test `tests/tests/gcs.rs`, which starts `crossroom-sitl serve`.
"""
import math
import sys
import time

from peer import check, command, connect, latest, mav, mavutil, named_mode, set_mode, setpoint, stream, wait_text

m = connect(int(sys.argv[1]))


hb = m.wait_heartbeat(timeout=10)
check(hb is not None and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1, "heartbeat from system 1 component 1")
check(hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4, "QUADROTOR / PX4")
check(mavutil.mode_string_v10(hb) == "LOITER", f"the ground station names the mode: {mavutil.mode_string_v10(hb)}")
check(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED == 0, "disarmed at start")
check(m.WIRE_PROTOCOL_VERSION == "2.0", "MAVLink 2 on the wire")

p0 = latest("LOCAL_POSITION_NED")
check(abs(p0.x + 16.0) < 0.1 and abs(p0.z + 1.5) < 0.1, f"LOCAL_POSITION_NED at the start (x={p0.x:.2f} z={p0.z:.2f})")

m.mav.param_request_list_send(1, 1)
params = {}
deadline = time.time() + 3
while time.time() < deadline:
    pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
    if pv is None:
        continue
    params[pv.param_id] = pv.param_value
    if len(params) == pv.param_count:
        break
check("COM_OF_LOSS_T" in params and abs(params["COM_OF_LOSS_T"] - 1.0) < 1e-6, f"PARAM_REQUEST_LIST answered ({len(params)} params)")

check(command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_TEMPORARILY_REJECTED, "offboard refused before setpoints stream")
stream(0.6)
check(command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED, "arm accepted")
setpoint()
check(command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED, "offboard accepted")
stream(0.3)
hb = latest("HEARTBEAT")
check(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == 6 << 16, "heartbeat says armed, offboard")
check(mavutil.mode_string_v10(hb) == "OFFBOARD", f"named OFFBOARD: {mavutil.mode_string_v10(hb)}")


check(set_mode("LOITER", streaming=True) == mav.MAV_RESULT_ACCEPTED and named_mode(streaming=True) == "LOITER", "set_mode('LOITER') by name")
check(set_mode("OFFBOARD", streaming=True) == mav.MAV_RESULT_ACCEPTED and named_mode(streaming=True) == "OFFBOARD", "set_mode('OFFBOARD') by name")
check(command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5) == mav.MAV_RESULT_ACCEPTED, "takeoff accepted")

a = latest("LOCAL_POSITION_NED")
stream(2.0, vx=0.5)
b = latest("LOCAL_POSITION_NED")
check(b.x - a.x > 0.5 and abs(b.y - a.y) < 0.2, f"forward moves north: dx={b.x - a.x:.2f} dy={b.y - a.y:.2f}")

a = latest("LOCAL_POSITION_NED")
stream(2.0, vz=-0.4)
b = latest("LOCAL_POSITION_NED")
check(a.z - b.z > 0.4, f"negative vz climbs: dz_up={a.z - b.z:.2f}")

y0 = latest("ATTITUDE").yaw
stream(2.0, yaw_rate=0.5)
y1 = latest("ATTITUDE").yaw
dyaw = math.atan2(math.sin(y1 - y0), math.cos(y1 - y0))
check(dyaw > 0.6, f"positive yaw rate turns clockwise: dyaw={dyaw:.2f}")

setpoint(vx=0.5, frame=mav.MAV_FRAME_BODY_FRD)
wait_text("setpoint refused")
check(True, "a setpoint in an unsupported frame is refused with a STATUSTEXT")

# Stop streaming: the offboard-loss failsafe holds the vehicle and says so.
text = wait_text("failsafe", timeout=4.0)
check("holding" in text, f"failsafe after setpoints stop: {text!r}")
time.sleep(1.2)
hb = latest("HEARTBEAT")
check(hb.custom_mode != 6 << 16, "left offboard after the failsafe")
a = latest("LOCAL_POSITION_NED")
time.sleep(1.0)
b = latest("LOCAL_POSITION_NED")
check(math.dist((a.x, a.y, a.z), (b.x, b.y, b.z)) < 0.15, "holding position")
check(command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED, "disarm accepted")
print("OK all")
