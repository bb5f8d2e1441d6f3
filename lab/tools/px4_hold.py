#!/usr/bin/env python3
"""How tightly PX4 SIH holds a fixed OFFBOARD setpoint, with its default position gains and
with others (docs/sitl.md, "PX4 position gains").

usage: px4_hold.py INSTANCE TRIAL [TRIAL ...]     (needs pymavlink)
  TRIAL: "unchanged" (the parameters as they are) or NAME=VALUE[,NAME=VALUE...] set before it;
         trials run in order on one flight, so a set parameter stays for the trials after it.

Start PX4 first: ../shared/sitl/px4/start_px4_sih.sh /tmp/px4 INSTANCE. The script takes off in
OFFBOARD to 10 m, and for each trial moves 6 m north, waits 12 s, then holds the setpoint for 20 s
at 10 Hz and prints the distance of the vehicle's own LOCAL_POSITION_NED from it (mean, max, the
mean offset) and how far the true position (SIH's HIL_STATE_QUATERNION on UDP 19410+INSTANCE)
wanders around its own mean.
"""
import math, statistics, struct, sys, time
from pymavlink import mavutil

inst, trials = int(sys.argv[1]), sys.argv[2:]
T0 = time.time()
def log(*a): print("[%6.1fs]" % (time.time() - T0), *a, flush=True)

link = mavutil.mavlink_connection("udpin:0.0.0.0:%d" % (14540 + inst), source_system=245, source_component=190)
truth_link = mavutil.mavlink_connection("udpin:0.0.0.0:%d" % (19410 + inst))
hb = link.wait_heartbeat(timeout=120)
tsys, tcomp = hb.get_srcSystem(), 1
st = {"pos": None, "armed": False, "mode": None, "truth": None}

def pump(dt):
    end = time.time() + dt
    while time.time() < end:
        msg = link.recv_match(blocking=True, timeout=0.01)
        if msg is not None:
            ty = msg.get_type()
            if ty == "HEARTBEAT" and msg.get_srcSystem() == tsys and msg.autopilot == 12:
                st["armed"] = bool(msg.base_mode & 128)
                st["mode"] = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            elif ty == "LOCAL_POSITION_NED":
                st["pos"] = (msg.x, msg.y, msg.z)
        t = truth_link.recv_match(blocking=False)
        while t is not None:
            if t.get_type() == "HIL_STATE_QUATERNION":
                st["truth"] = (t.lat * 1e-7, t.lon * 1e-7)
            t = truth_link.recv_match(blocking=False)

def set_param(name, value):
    # Read it first: its type decides the packing (PX4 sends integers bytewise).
    link.mav.param_request_read_send(tsys, tcomp, name.encode(), -1)
    r = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=2.0)
    if r is None or r.param_id != name:
        sys.exit("no PARAM_VALUE for %s" % name)
    is_int = r.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
    raw = struct.unpack("f", struct.pack("i", int(value)))[0] if is_int else float(value)
    link.mav.param_set_send(tsys, tcomp, name.encode(), raw, r.param_type)
    r = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=2.0)
    log("param", name, "->", r.param_value if r else "no echo")

sp, last = [0.0, 0.0, -10.0], [0.0]
def run(sec, cond=None):
    end = time.time() + sec
    while time.time() < end:
        if time.time() - last[0] >= 0.1:
            link.mav.set_position_target_local_ned_send(0, tsys, tcomp, 1, 2552, sp[0], sp[1], sp[2], 0, 0, 0, 0, 0, 0, 0.0, 0)
            last[0] = time.time()
        pump(0.02)
        if cond and cond():
            return True
    return False

link.mav.command_long_send(tsys, tcomp, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 100000, 0, 0, 0, 0, 0)
run(60, lambda: st["pos"] is not None)
for _ in range(120):
    run(0.5)
    link.mav.command_long_send(tsys, tcomp, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    link.mav.command_long_send(tsys, tcomp, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    run(0.5)
    if st["armed"] and st["mode"] == (6, 0):
        break
else:
    sys.exit("could not arm in OFFBOARD")
run(40, lambda: st["pos"][2] < -9.7)
run(5)

def metres_ne(a, b):
    return ((a[0] - b[0]) * 111319.5, (a[1] - b[1]) * 111319.5 * math.cos(math.radians(b[0])))

for trial in trials:
    if trial != "unchanged":
        for kv in trial.split(","):
            k, v = kv.split("=")
            set_param(k, v)
    sp[0] += 6.0
    run(12)
    samples, end = [], time.time() + 20
    while time.time() < end:
        run(0.1)
        samples.append((st["pos"], st["truth"]))
    d = [math.hypot(p[0] - sp[0], p[1] - sp[1]) for p, _ in samples]
    off = (statistics.mean(p[0] for p, _ in samples) - sp[0], statistics.mean(p[1] for p, _ in samples) - sp[1])
    truths = [metres_ne(t, samples[0][1]) for _, t in samples if t]
    line = "%s: estimate from the setpoint mean %.3f m, max %.3f m, mean offset (%.2f, %.2f) m" % (trial, statistics.mean(d), max(d), *off)
    if truths:
        centre = (statistics.mean(a for a, _ in truths), statistics.mean(b for _, b in truths))
        w = [math.hypot(a - centre[0], b - centre[1]) for a, b in truths]
        line += "; truth around its mean %.3f m, max %.3f m" % (statistics.mean(w), max(w))
    log(line)
link.mav.command_long_send(tsys, tcomp, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0)
