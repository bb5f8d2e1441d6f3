"""pymavlink as the vehicle, checking what our MAVLink backend sends (`dreamfly mavlink-preflight`,
the code path the edge flies with): GCS heartbeats at 1 Hz, stream requests, GUIDED, arm,
take-off altitude, body-offset targets in frame 9 with the position-only mask, relative
CONDITION_YAW, BRAKE for hover, LAND."""
import math
import threading
import time

from common import check, free_udp_port, ml, mavutil, start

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
                veh.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                       state["mode"], ml.MAV_STATE_ACTIVE)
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
                state["mode"] = int(m.param2)
                if state["mode"] == 9:
                    state["d"] = 0.0
            elif c == ml.MAV_CMD_COMPONENT_ARM_DISARM:
                state["armed"] = m.param1 == 1
            elif c == ml.MAV_CMD_NAV_TAKEOFF:
                state["d"] = -m.param7
            elif c == ml.MAV_CMD_CONDITION_YAW:
                sign = -1 if m.param3 < 0 else 1
                state["yaw"] = state["yaw"] + sign * math.radians(m.param1) if m.param4 == 1 else math.radians(m.param1)
            veh.mav.command_ack_send(c, ml.MAV_RESULT_ACCEPTED)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and m.coordinate_frame == ml.MAV_FRAME_BODY_OFFSET_NED:
            y = state["yaw"]
            state["n"] += m.x * math.cos(y) - m.y * math.sin(y)
            state["e"] += m.x * math.sin(y) + m.y * math.cos(y)
            state["d"] += m.z


threads = [threading.Thread(target=f, daemon=True) for f in (stream, serve)]
for t in threads:
    t.start()
edge = start(["mavlink-preflight", "--url", f"udpout:127.0.0.1:{port}", "--alt", "12"])
try:
    out, _ = edge.communicate(timeout=60)
finally:
    stop.set()
print(out)
check(edge.returncode == 0 and "preflight passed" in out, "the preflight passed against the Python vehicle")

msgs = [m for _, m in seen]
cmds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
def commands(c):
    return [m for m in cmds if m.command == c]
beats = [t for t, m in seen if m.get_type() == "HEARTBEAT"]
check(all(m.type == ml.MAV_TYPE_GCS for m in msgs if m.get_type() == "HEARTBEAT"), "our heartbeats say GCS")
gaps = [b - a for a, b in zip(beats, beats[1:])]
check(len(beats) >= 2 and all(0.8 < g < 1.3 for g in gaps), f"heartbeat at 1 Hz (gaps {[round(g, 2) for g in gaps]})")
intervals = sorted(int(m.param1) for m in commands(ml.MAV_CMD_SET_MESSAGE_INTERVAL))
check(intervals == [30, 32] and all(m.param2 == 100000 for m in commands(ml.MAV_CMD_SET_MESSAGE_INTERVAL)),
      "asks for ATTITUDE and LOCAL_POSITION_NED at 10 Hz")
modes = [int(m.param2) for m in commands(ml.MAV_CMD_DO_SET_MODE)]
check(modes[0] == 4 and modes[-2:] == [17, 9], f"GUIDED first, BRAKE for hover, LAND last (modes {modes})")
check(all(m.param1 == 1 for m in commands(ml.MAV_CMD_DO_SET_MODE)), "DO_SET_MODE with the custom-mode flag")
check([m.param1 for m in commands(ml.MAV_CMD_COMPONENT_ARM_DISARM)] == [1], "arms once")
check([m.param7 for m in commands(ml.MAV_CMD_NAV_TAKEOFF)] == [12], "takes off to 12 m")
targets = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
check(len(targets) == 2 and all(t.coordinate_frame == 9 and t.type_mask == 3576 for t in targets),
      "moves are frame 9 (BODY_OFFSET_NED) with type mask 3576")
check((round(targets[0].x, 3), targets[0].y, targets[0].z) == (3.0, 0.0, 0.0), "forward 3 m is x = 3 in the body frame")
check(targets[1].x == 0 and targets[1].z < 0, "up is a negative body z")
yaws = commands(ml.MAV_CMD_CONDITION_YAW)
check(len(yaws) == 1 and (yaws[0].param1, yaws[0].param3, yaws[0].param4) == (30, -1, 1),
      "turn left is CONDITION_YAW 30°, counter-clockwise, relative")
check(all(m.target_system == 1 for m in cmds), "commands address the vehicle's system id")
