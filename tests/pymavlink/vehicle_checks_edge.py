"""pymavlink as the vehicle, checking what our MAVLink backend sends (`dreamfly mavlink-preflight`,
the code path the edge flies with). Both firmwares: GCS heartbeats at 1 Hz, stream requests,
arm once, DO_SET_MODE with the custom-mode flag, every target an absolute LOCAL_NED position
and heading (frame 1, mask 2552: a move keeps the heading, a turn is the target's yaw), no
CONDITION_YAW, hover as the same target held. `ardupilot` (default): GUIDED, take-off altitude,
each target sent once, LAND. `px4`: the setpoint streamed above 2 Hz before OFFBOARD (main
mode 6) is asked for and all along after it, AUTO.LAND (main 4, sub 6)."""
import math
import sys
import threading
import time

from common import check, free_udp_port, ml, mavutil, start

FIRMWARE = sys.argv[1] if len(sys.argv) > 1 else "ardupilot"
PX4 = FIRMWARE == "px4"
AUTOPILOT = ml.MAV_AUTOPILOT_PX4 if PX4 else ml.MAV_AUTOPILOT_ARDUPILOTMEGA
LAND = (4 << 16) | (6 << 24) if PX4 else 9

port = free_udp_port()
veh = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                 dialect="ardupilotmega")
state = {"mode": 0, "armed": False, "n": 0.0, "e": 0.0, "d": 0.0, "yaw": 0.0}
seen = []
stop = threading.Event()


def stream():
    """Heartbeat 1 Hz, position and attitude 10 Hz, from the (teleporting) state."""
    last_hb = 0.0
    while not stop.is_set():
        now = time.time()
        try:
            if now - last_hb > 1.0:
                base = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ml.MAV_MODE_FLAG_SAFETY_ARMED if state["armed"] else 0)
                veh.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, AUTOPILOT, base, state["mode"], ml.MAV_STATE_ACTIVE)
                last_hb = now
            t = int(now * 1000) & 0xFFFFFFFF
            veh.mav.local_position_ned_send(t, state["n"], state["e"], state["d"], 0, 0, 0)
            veh.mav.attitude_send(t, 0, 0, state["yaw"], 0, 0, 0)
        except OSError:
            pass  # on udpin there is nobody to send to until the edge has spoken
        time.sleep(0.1)


def serve():
    while not stop.is_set():
        m = veh.recv_match(blocking=True, timeout=0.1)
        if m is None or m.get_type() == "BAD_DATA":
            continue
        seen.append((time.time(), m))
        kind = m.get_type()
        if kind == "COMMAND_LONG":
            c = m.command
            if c == ml.MAV_CMD_DO_SET_MODE:
                state["mode"] = (int(m.param2) << 16) | (int(m.param3) << 24) if PX4 else int(m.param2)
                if state["mode"] == LAND:
                    state["d"], state["armed"] = 0.0, False  # lands at once, and disarms
            elif c == ml.MAV_CMD_COMPONENT_ARM_DISARM:
                state["armed"] = m.param1 == 1
            elif c == ml.MAV_CMD_NAV_TAKEOFF:
                state["d"] = -m.param7
            veh.mav.command_ack_send(c, ml.MAV_RESULT_ACCEPTED)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and state["mode"] == (6 << 16 if PX4 else 4) and state["armed"]:
            if m.coordinate_frame == ml.MAV_FRAME_LOCAL_NED:
                state.update(n=m.x, e=m.y, d=m.z, yaw=m.yaw)


threads = [threading.Thread(target=f, daemon=True) for f in (stream, serve)]
for t in threads:
    t.start()
edge = start(["mavlink-preflight", "--url", f"udpout:127.0.0.1:{port}", "--alt", "12",
              "--actions", "forward_3m,turn_left,up", "--hover-s", "1"])
try:
    out, _ = edge.communicate(timeout=60)
finally:
    stop.set()
print(out)
check(edge.returncode == 0 and "preflight passed" in out, f"the preflight passed against the Python {FIRMWARE} vehicle")
check(("Px4" if PX4 else "ArduPilot") in out, "firmware learnt from the heartbeat")

msgs = [m for _, m in seen]
cmds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
def commands(c):
    return [m for m in cmds if m.command == c]
def when(pred):
    return [t for t, m in seen if pred(m)]
beats = when(lambda m: m.get_type() == "HEARTBEAT")
check(all(m.type == ml.MAV_TYPE_GCS for m in msgs if m.get_type() == "HEARTBEAT"), "our heartbeats say GCS")
gaps = [b - a for a, b in zip(beats, beats[1:])]
check(len(beats) >= 2 and all(0.8 < g < 1.3 for g in gaps), f"heartbeat at 1 Hz (gaps {[round(g, 2) for g in gaps]})")
intervals = sorted((int(m.param1), m.param2) for m in commands(ml.MAV_CMD_SET_MESSAGE_INTERVAL))
check(intervals == [(30, 100000), (32, 100000), (245, 1000000)],
      "asks for ATTITUDE and LOCAL_POSITION_NED at 10 Hz, EXTENDED_SYS_STATE at 1 Hz")
check(all(m.param1 == 1 for m in commands(ml.MAV_CMD_DO_SET_MODE)), "DO_SET_MODE with the custom-mode flag")
check([m.param1 for m in commands(ml.MAV_CMD_COMPONENT_ARM_DISARM)] == [1], "arms once")
check(all(m.target_system == 1 for m in cmds), "commands address the vehicle's system id")
targets = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

check(all(t.coordinate_frame == 1 and t.type_mask == 2552 for t in targets),
      "targets are frame 1 (LOCAL_NED) with type mask 2552 (position + yaw)")
check(not commands(ml.MAV_CMD_CONDITION_YAW), "no CONDITION_YAW: the heading is in every target")
poses = []
for t in targets:
    p = (round(t.x, 2), round(t.y, 2), round(t.z, 2), round(math.degrees(t.yaw)))
    if not poses or poses[-1] != p:
        poses.append(p)
if not PX4:
    modes = [int(m.param2) for m in commands(ml.MAV_CMD_DO_SET_MODE)]
    check(modes == [4, 9], f"GUIDED, the hover held in it, LAND last (modes {modes})")
    check([m.param7 for m in commands(ml.MAV_CMD_NAV_TAKEOFF)] == [12], "takes off to 12 m")
    check(poses == [(0, 0, -12, 0), (3, 0, -12, 0), (3, 0, -12, -30), (3, 0, -15, -30)],
          f"holds the take-off heading, forward 3 m north, turn left 30°, up 3 m keeping it (targets {poses})")
    check(len(targets) == len(poses) + 1, f"each target sent once, the last again as the hover's hold ({len(targets)})")
else:
    modes = [(int(m.param2), int(m.param3)) for m in commands(ml.MAV_CMD_DO_SET_MODE)]
    check(modes == [(6, 0), (4, 6)], f"OFFBOARD once, then AUTO.LAND (main, sub: {modes})")
    check(not commands(ml.MAV_CMD_NAV_TAKEOFF), "no NAV_TAKEOFF: PX4 flies on the setpoint")
    check(poses == [(0, 0, 0, 0), (0, 0, -12, 0), (3, 0, -12, 0), (3, 0, -12, -30), (3, 0, -15, -30)],
          f"holds on the ground, climbs to 12 m, forward 3 m, turn left, up 3 m (setpoints {poses})")
    offboard_at = when(lambda m: m.get_type() == "COMMAND_LONG" and m.command == ml.MAV_CMD_DO_SET_MODE)[0]
    land_at = when(lambda m: m.get_type() == "COMMAND_LONG" and m.command == ml.MAV_CMD_DO_SET_MODE)[1]
    sp = when(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    before = [t for t in sp if t < offboard_at]
    check(len(before) >= 5 and offboard_at - before[-1] < 0.5, f"{len(before)} setpoints streamed before OFFBOARD")
    during = [t for t in sp if offboard_at < t < land_at]
    gaps = [b - a for a, b in zip(during, during[1:])]
    check(len(during) >= 3 and max(gaps) < 0.5, f"{len(during)} setpoints in OFFBOARD, above 2 Hz all along (longest gap {max(gaps):.2f} s)")
    check(not [t for t in sp if t > land_at + 0.3], "the stream stops once AUTO.LAND has it")
    alts = sorted({round(t.z, 1) for t in targets})
    check(alts == [-15.0, -12.0, 0.0], f"holds on the ground, climbs to 12 m, then Up 3 m (altitudes {alts})")
    yaws = sorted({round(math.degrees(t.yaw)) for t in targets})
    check(yaws == [-30, 0], f"turn left is a setpoint yaw 30° counter-clockwise (yaws {yaws})")
