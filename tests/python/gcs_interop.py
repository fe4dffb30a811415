"""A real MAVLink peer against the SITL: pymavlink as a ground station on the GCS port.

Usage: gcs_interop.py PORT. Exits 0 and prints 'OK' lines on success; any failed check
raises. Run by the Rust test `tests/tests/gcs.rs`, which starts `crossroom-sitl serve`.
"""
import math
import os
import sys
import time

os.environ["MAVLINK20"] = "1"  # we may speak first: use MAVLink 2 from the start
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
port = int(sys.argv[1])
m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)


def check(cond, what):
    if not cond:
        raise SystemExit(f"FAIL: {what}")
    print(f"OK {what}")


def latest(kind, timeout=3.0):
    """The newest message of a kind: drain what is queued, then wait for one."""
    last = None
    while True:
        msg = m.recv_match(type=kind, blocking=False)
        if msg is None:
            break
        last = msg
    if last is not None:
        return last
    msg = m.recv_match(type=kind, blocking=True, timeout=timeout)
    if msg is None:
        raise SystemExit(f"FAIL: no {kind} within {timeout}s")
    return msg


def setpoint(vx=0.0, vz=0.0, yaw_rate=0.0, frame=mav.MAV_FRAME_BODY_NED, mask=1479):
    m.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, 0, 0, 0, vx, 0, vz, 0, 0, 0, 0, yaw_rate)


def stream(seconds, **kw):
    end = time.time() + seconds
    while time.time() < end:
        setpoint(**kw)
        time.sleep(0.05)


def command(cmd, *params):
    params = list(params) + [0] * (7 - len(params))
    m.mav.command_long_send(1, 1, cmd, 0, *params)
    deadline = time.time() + 3
    while time.time() < deadline:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
        if ack is not None and ack.command == cmd:
            return ack.result
    raise SystemExit(f"FAIL: no COMMAND_ACK for {cmd}")


def wait_text(fragment, timeout=4.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        t = m.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
        if t is not None and fragment in t.text:
            return t.text
    raise SystemExit(f"FAIL: no STATUSTEXT containing {fragment!r}")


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


def set_mode_by_name(name):
    """pymavlink's set_mode with a PX4 mode name (MAV_CMD_DO_SET_MODE), acknowledged."""
    m.set_mode(name)
    deadline = time.time() + 3
    while time.time() < deadline:
        setpoint()
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if ack is not None and ack.command == mav.MAV_CMD_DO_SET_MODE:
            return ack.result
    raise SystemExit(f"FAIL: no COMMAND_ACK for set_mode({name!r})")


def named_mode():
    stream(1.2)  # a fresh heartbeat (1 Hz), setpoints streaming meanwhile
    return mavutil.mode_string_v10(latest("HEARTBEAT"))


check(set_mode_by_name("LOITER") == mav.MAV_RESULT_ACCEPTED and named_mode() == "LOITER", "set_mode('LOITER') by name")
check(set_mode_by_name("OFFBOARD") == mav.MAV_RESULT_ACCEPTED and named_mode() == "OFFBOARD", "set_mode('OFFBOARD') by name")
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
