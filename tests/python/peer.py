"""Ground-station helpers shared by the pymavlink interop scripts: one connection, as a
ground station (system 255, component 190) listening on the SITL's GCS port.

Call `connect(port)` first; every other function uses that connection.
"""
import os
import time

os.environ["MAVLINK20"] = "1"  # we may speak first: use MAVLink 2 from the start
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
m = None


def connect(port):
    global m
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    return m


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


def set_mode(name, streaming=False):
    """pymavlink's set_mode by the autopilot's mode name (MAV_CMD_DO_SET_MODE), acknowledged;
    with `streaming`, zero-velocity setpoints keep an offboard stream alive meanwhile."""
    m.set_mode(name)
    deadline = time.time() + 3
    while time.time() < deadline:
        if streaming:
            setpoint()
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if ack is not None and ack.command == mav.MAV_CMD_DO_SET_MODE:
            return ack.result
    raise SystemExit(f"FAIL: no COMMAND_ACK for set_mode({name!r})")


def named_mode(wait=1.2, streaming=False):
    """The mode a fresh heartbeat (1 Hz) names, by the autopilot it says it is; with
    `streaming`, setpoints stream while it waits."""
    if streaming:
        stream(wait)
    else:
        time.sleep(wait)
    return mavutil.mode_string_v10(latest("HEARTBEAT"))


def first_of_each(wanted, timeout=3.0):
    """The first message of each kind in `wanted` (kind -> predicate) to arrive; None for a
    kind that did not within `timeout`."""
    got = {kind: None for kind in wanted}
    deadline = time.time() + timeout
    while time.time() < deadline and any(v is None for v in got.values()):
        msg = m.recv_match(type=list(wanted), blocking=True, timeout=0.5)
        if msg is not None and got[msg.get_type()] is None and wanted[msg.get_type()](msg):
            got[msg.get_type()] = msg
    return got
