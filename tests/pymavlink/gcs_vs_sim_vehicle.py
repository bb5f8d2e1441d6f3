"""pymavlink as a ground station against `dreamfly sim-vehicle`: an independent MAVLink
implementation checks the vehicle's ArduCopter GUIDED semantics (heartbeat identity, mode
changes, arming, take-off, body-offset targets, yaw, BRAKE, LAND, NACKs)."""
import math

from common import check, free_udp_port, ml, mavutil, start, wait_for

port = free_udp_port()
vehicle = start(["sim-vehicle", "--url", f"udpin:127.0.0.1:{port}", "--speed", "20", "--climb", "10",
                 "--yaw-rate", "180"])
try:
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, dialect="ardupilotmega")
    hb = None
    for _ in range(50):
        gcs.mav.heartbeat_send(ml.MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, ml.MAV_STATE_ACTIVE)
        hb = wait_for(gcs, "HEARTBEAT", 0.2)
        if hb:
            break
    check(hb is not None, "the vehicle sends HEARTBEAT once we speak")
    check(hb.type == ml.MAV_TYPE_QUADROTOR and hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA,
          "it is a quadrotor with an ArduPilot autopilot")
    sysid, compid = hb.get_srcSystem(), hb.get_srcComponent()

    def command(cmd, p1=0, p2=0, p3=0, p4=0, p5=0, p6=0, p7=0):
        gcs.mav.command_long_send(sysid, compid, cmd, 0, p1, p2, p3, p4, p5, p6, p7)
        ack = wait_for(gcs, "COMMAND_ACK", 3.0, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    check(command(ml.MAV_CMD_NAV_TAKEOFF, p7=10) == ml.MAV_RESULT_FAILED, "take-off while disarmed is NACKed")
    check(command(ml.MAV_CMD_DO_SET_MODE, 1, 99) == ml.MAV_RESULT_FAILED, "an unknown mode is refused")
    check(command(ml.MAV_CMD_DO_SET_MODE, 1, 4) == ml.MAV_RESULT_ACCEPTED, "GUIDED accepted")
    check(wait_for(gcs, "HEARTBEAT", 3, lambda m: m.custom_mode == 4) is not None, "the heartbeat reports GUIDED")
    check(command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ml.MAV_RESULT_ACCEPTED, "arming accepted")
    armed = wait_for(gcs, "HEARTBEAT", 3, lambda m: m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)
    check(armed is not None, "the heartbeat reports armed")
    check(command(ml.MAV_CMD_NAV_TAKEOFF, p7=10) == ml.MAV_RESULT_ACCEPTED, "take-off accepted")
    check(wait_for(gcs, "LOCAL_POSITION_NED", 5, lambda m: abs(m.z + 10) < 0.2) is not None, "climbs to 10 m (z = -10)")

    gcs.mav.set_position_target_local_ned_send(0, sysid, compid, ml.MAV_FRAME_BODY_OFFSET_NED, 3576,
                                               5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    check(wait_for(gcs, "LOCAL_POSITION_NED", 5, lambda m: abs(m.x - 5) < 0.2 and abs(m.y) < 0.2) is not None,
          "a 5 m body-offset target at heading 0 moves 5 m north")
    check(command(ml.MAV_CMD_CONDITION_YAW, 90, 30, 1, 1) == ml.MAV_RESULT_ACCEPTED, "relative yaw accepted")
    check(wait_for(gcs, "ATTITUDE", 5, lambda m: abs(math.degrees(m.yaw) - 90) < 1) is not None,
          "turns 90° clockwise")
    gcs.mav.set_position_target_local_ned_send(0, sysid, compid, ml.MAV_FRAME_BODY_OFFSET_NED, 3576,
                                               4, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    check(wait_for(gcs, "LOCAL_POSITION_NED", 5, lambda m: abs(m.x - 5) < 0.2 and abs(m.y - 4) < 0.2) is not None,
          "forward after the turn is east")
    check(command(ml.MAV_CMD_DO_SET_MODE, 1, 17) == ml.MAV_RESULT_ACCEPTED, "BRAKE accepted")
    check(command(ml.MAV_CMD_DO_REPOSITION) == ml.MAV_RESULT_UNSUPPORTED, "an unknown command is UNSUPPORTED")
    check(command(ml.MAV_CMD_DO_SET_MODE, 1, 9) == ml.MAV_RESULT_ACCEPTED, "LAND accepted")
    check(wait_for(gcs, "LOCAL_POSITION_NED", 8, lambda m: abs(m.z) < 0.05) is not None, "lands")
    landed = wait_for(gcs, "HEARTBEAT", 3, lambda m: not (m.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED))
    check(landed is not None, "disarms on the ground")
finally:
    vehicle.kill()
