"""Shared by the pymavlink cross-checks: free ports, the dreamfly binary, assertions."""
import os
import socket
import subprocess
import sys
import time

from pymavlink import mavutil

BIN = os.environ.get("DREAMFLY_BIN", "target/debug/dreamfly")
ml = mavutil.mavlink


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def check(cond, what):
    if not cond:
        print(f"not ok - {what}")
        sys.exit(1)
    print(f"ok - {what}")


def start(args):
    return subprocess.Popen([BIN, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(conn, kind, timeout=5.0, cond=lambda m: True):
    """The first message of `kind` satisfying `cond` within `timeout` s, else None."""
    end = time.time() + timeout
    while time.time() < end:
        m = conn.recv_match(type=kind, blocking=True, timeout=0.2)
        if m is not None and cond(m):
            return m
    return None
