"""The official xArm Python SDK (xarm-python-sdk 1.18.4) against the simulated arm.

Usage: python xarm_sdk_check.py CONTROL_PORT
Connects, enables, moves (linear and joint, waiting), switches the vacuum gripper on and off and
reads its sensor. Prints each step; exits 0 only when every step gives the expected result.
"""
import sys

from xarm.core.config.x_config import XCONF

XCONF.SocketConf.TCP_CONTROL_PORT = int(sys.argv[1])  # the simulator's unprivileged port
from xarm.wrapper import XArmAPI  # noqa: E402

failures = []


def check(name, got, want):
    ok = got == want
    print(("ok    " if ok else "FAIL  ") + f"{name}: {got!r}" + ("" if ok else f" (expected {want!r})"))
    if not ok:
        failures.append(name)


arm = XArmAPI("127.0.0.1", forbid_uds=True, check_robot_sn=False)
check("connected", arm.connected, True)
check("version", arm.version.endswith("2.5.0"), True)
check("motion_enable", arm.motion_enable(enable=True), 0)
check("set_mode", arm.set_mode(0), 0)
check("set_state", arm.set_state(0), 0)
code, pos = arm.get_position()
check("get_position", code, 0)
check("set_position", arm.set_position(x=250, y=20, z=150, roll=180, pitch=0, yaw=0, speed=200, wait=True), 0)
code, pos = arm.get_position()
check("position reached", [round(v) for v in pos[:3]], [250, 20, 150])
check("set_servo_angle", arm.set_servo_angle(angle=[0, -10, -20, 0, 30, 0], speed=50, wait=True), 0)
check("vacuum on", arm.set_vacuum_gripper(True, wait=True, timeout=3), 0)
check("vacuum sensor holds", arm.get_vacuum_gripper(), (0, 1))
check("vacuum off", arm.set_vacuum_gripper(False), 0)
check("vacuum sensor off", arm.get_vacuum_gripper(), (0, -1))
check("error/warning", arm.get_err_warn_code(), (0, [0, 0]))
arm.disconnect()
sys.exit(1 if failures else 0)
