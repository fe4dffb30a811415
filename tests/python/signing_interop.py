"""MAVLink 2 message signing against an independent implementation: pymavlink.

Usage: signing_interop.py PORT KEYHEX. The SITL (`crossroom-sitl serve --signing-key`) was
started by the Rust test `tests/tests/gcs.rs` with that key and streams to PORT. Checks:
pymavlink, holding the key, verifies the SITL's signed heartbeats and its signed ARM is
obeyed; an ARM signed with another key and an unsigned ARM are ignored. Prints 'OK' lines;
any failed check exits non-zero.
"""
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
port, key = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)


def check(cond, what):
    if not cond:
        raise SystemExit(f"FAIL: {what}")
    print(f"OK {what}", flush=True)


def armed(timeout=2.0):
    """The armed flag of the newest heartbeat from the autopilot."""
    last, deadline = None, time.time() + timeout
    while time.time() < deadline:
        hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        if hb is not None and hb.get_srcComponent() == 1:
            last = hb
    if last is None:
        raise SystemExit("FAIL: no heartbeat")
    return bool(last.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def arm(value):
    m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, value, 0, 0, 0, 0, 0, 0)


# Without the key, pymavlink refuses the SITL's signed frames: none of them parses.
m.setup_signing(bytes(32), sign_outgoing=True, allow_unsigned_callback=None, link_id=7)
deadline, seen = time.time() + 1.5, 0
while time.time() < deadline:
    if m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is not None:
        seen += 1
check(seen == 0, "the SITL's frames fail pymavlink's check under another key")
# Its ARM, signed with that other key, is ignored.
arm(1)
m.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None, link_id=7)
check(not armed(), "an ARM signed with another key is ignored")
# Unsigned: pymavlink sends plain MAVLink 2 frames once signing is off.
m.mav.signing.sign_outgoing = False
arm(1)
m.mav.signing.sign_outgoing = True
check(not armed(), "an unsigned ARM is ignored")
# With the key: the SITL's heartbeats verify, and a signed ARM is obeyed.
hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
check(hb is not None and m.mav.signing.goodsig_count > 0, f"signed heartbeats verify ({m.mav.signing.goodsig_count} good signatures)")
arm(1)
ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
check(ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, "a signed ARM is acknowledged")
check(armed(), "and the vehicle is armed")
print("OK all", flush=True)
