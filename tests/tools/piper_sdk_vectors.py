#!/usr/bin/env python3
"""Writes reference vectors for the Piper CAN codec from Agilex's own piper_sdk code.

Usage (the SDK is never vendored: pass a checkout of github.com/agilexrobotics/piper_sdk, v0.6.1):

    /usr/bin/python3 tests/tools/piper_sdk_vectors.py --sdk /path/to/piper_sdk \
        --out tests/data/piper_sdk_vectors.json

The SDK imports python-can (Debian: apt-get install python3-can). No CAN interface is opened: the
interface object is created with can_auto_init=False and its sender is replaced by a recorder, so
the frames are exactly what the SDK's public calls (EnablePiper, EmergencyStop, JointCtrl, ...)
would put on the bus. Feedback frames go through the interface's own ParseCANFrame, so decoded
values and the abnormal-data filter decisions are the SDK's.
"""

import argparse
import json
import math
import sys


def load_sdk(path):
    sys.path.insert(0, path)
    import can  # noqa: F401  (the SDK needs it; fail early with a clear message)
    import piper_sdk
    from piper_sdk import C_PiperInterface_V2
    from piper_sdk.piper_msgs.msg_v2 import PiperMessage
    from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2
    from piper_sdk.version import PiperSDKVersion
    return piper_sdk, C_PiperInterface_V2, PiperMessage, C_PiperParserV2, PiperSDKVersion


class Recorder:
    """Stands in for the SDK's C_STD_CAN: records every frame instead of sending it."""

    def __init__(self, status_enum):
        self.CAN_STATUS = status_enum
        self.frames = []

    def SendCanMessage(self, arbitration_id, data, *args, **kwargs):
        self.frames.append({"id": int(arbitration_id), "data": [int(b) & 0xFF for b in data]})
        return self.CAN_STATUS.SEND_MESSAGE_SUCCESS


def make_interface(C_PiperInterface_V2):
    from piper_sdk.hardware_port import C_STD_CAN  # The class the interface sends through.
    # The interface is a per-name singleton; a fresh name gives a fresh object.
    make_interface.count = getattr(make_interface, "count", 0) + 1
    piper = C_PiperInterface_V2(can_name="vectors%d" % make_interface.count, can_auto_init=False)
    rec = Recorder(C_STD_CAN.CAN_STATUS)
    piper._C_PiperInterface_V2__arm_can = rec
    return piper, rec


def encode_vectors(C_PiperInterface_V2):
    out = []

    def add(kind, call, fields, fn):
        piper, rec = make_interface(C_PiperInterface_V2)
        fn(piper)
        out.append({"kind": kind, "call": call, "fields": fields, "frames": rec.frames})

    add("motion_ctrl_1", "EmergencyStop(0x01)", {"emergency": 1, "track": 0, "drag_teach": 0},
        lambda p: p.EmergencyStop(0x01))
    add("motion_ctrl_1", "ResetPiper()", {"emergency": 2, "track": 0, "drag_teach": 0}, lambda p: p.ResetPiper())
    for e, t, d in [(0, 0, 0), (0, 1, 0), (0, 8, 0), (0, 0, 1), (0, 0, 7), (1, 3, 2)]:
        add("motion_ctrl_1", "MotionCtrl_1(%d, %d, %d)" % (e, t, d), {"emergency": e, "track": t, "drag_teach": d},
            lambda p, e=e, t=t, d=d: p.MotionCtrl_1(e, t, d))
    for args in [(0x01, 0x01, 50, 0x00, 0, 0x00), (0x01, 0x00, 100, 0x00, 0, 0x01), (0x01, 0x01, 30, 0xFF, 0, 0x00),
                 (0x01, 0x01, 100, 0xAD, 0, 0x00), (0x00, 0x05, 0, 0x00, 255, 0x03), (0x07, 0x02, 7, 0x00, 12, 0x02)]:
        fields = dict(zip(["ctrl_mode", "move_mode", "speed", "mit_mode", "dwell", "install_pos"], args))
        add("motion_ctrl_2", "MotionCtrl_2%s" % (args,), fields, lambda p, a=args: p.MotionCtrl_2(*a))
    for q in [[0, 0, 0, 0, 0, 0], [90000, -45500, -169997, 99981, -69901, 119977],
              [-150000, 179909, 0, -100000, 70000, -120000], [1, -1, 2147483647, -2147483648, 12345, -54321]]:
        add("joint_ctrl", "JointCtrl%s" % (tuple(q),), {"joints_mdeg": q}, lambda p, q=q: p.JointCtrl(*q))
    for pose in [[100000, -50000, 200000, -90000, 0, 180000], [0, 0, 0, 0, 0, 0], [-650000, 650000, 5000, 179999, -89999, -180000]]:
        add("end_pose_ctrl", "EndPoseCtrl%s" % (tuple(pose),), {"pose": pose}, lambda p, v=pose: p.EndPoseCtrl(*v))
    for g in [(50000, 1000, 0x01, 0x00), (70000, 5000, 0x03, 0xAE), (0, 0, 0x00, 0x00), (-1000, 2500, 0x02, 0x00)]:
        fields = dict(zip(["stroke_um", "effort", "code", "set_zero"], g))
        add("gripper_ctrl", "GripperCtrl%s" % (g,), fields, lambda p, g=g: p.GripperCtrl(*g))
    add("motor_enable", "EnablePiper()", {"motor": 7, "enable": True}, lambda p: p.EnablePiper())
    add("motor_enable", "DisablePiper()", {"motor": 7, "enable": False}, lambda p: p.DisablePiper())
    for m in [1, 6, 7, 0xFF]:
        add("motor_enable", "EnableArm(%d)" % m, {"motor": m, "enable": True}, lambda p, m=m: p.EnableArm(m))
        add("motor_enable", "DisableArm(%d)" % m, {"motor": m, "enable": False}, lambda p, m=m: p.DisableArm(m))
    for m, c in [(1, 0x01), (6, 0x01), (3, 0x02)]:
        add("motor_limit_query", "SearchMotorMaxAngleSpdAccLimit(%d, %d)" % (m, c), {"motor": m, "content": c},
            lambda p, m=m, c=c: p.SearchMotorMaxAngleSpdAccLimit(m, c))
    for args in [(7, 0, 0, 500, 0xAE), (3, 0, 0, 500, 0xAE), (6, 0, 0xAE, 300, 0), (7, 0, 0, 0x7FFF, 0xAE)]:
        fields = dict(zip(["motor", "set_zero", "acc_effective", "max_acc", "clear_error"], args))
        add("joint_config", "JointConfig%s" % (args,), fields, lambda p, a=args: p.JointConfig(*a))
    for args in [(0x02, 0x00, 0x00, 0x00, 0x00), (0x01, 0x00, 0x00, 0x00, 0x00), (0x00, 0x02, 0x00, 0x00, 0x00),
                 (0x00, 0x00, 0x01, 0xAE, 0x02)]:
        fields = dict(zip(["enquiry", "setting", "feedback_48x", "load_effective", "load"], args))
        add("param_enquiry", "ArmParamEnquiryAndConfig%s" % (args,), fields,
            lambda p, a=args: p.ArmParamEnquiryAndConfig(*a))
    for levels in [[1, 1, 1, 1, 1, 1], [0, 2, 4, 6, 8, 3]]:
        add("crash_protection_config", "CrashProtectionConfig%s" % (tuple(levels),), {"levels": levels},
            lambda p, l=levels: p.CrashProtectionConfig(*l))
    add("firmware_query", "SearchPiperFirmwareVersion()", {}, lambda p: p.SearchPiperFirmwareVersion())
    return out


def decode_vectors(C_PiperInterface_V2, PiperMessage, C_PiperParserV2):
    import can
    parser = C_PiperParserV2()
    out = []

    def frame(can_id, data):
        return can.Message(arbitration_id=can_id, data=bytearray(data), timestamp=1.0, is_extended_id=False)

    def raw(can_id, data):
        msg = PiperMessage()
        assert parser.DecodeMessage(frame(can_id, data), msg), hex(can_id)
        return msg

    def enum_value(e):
        return int(e.value) if hasattr(e, "value") else int(e)

    status_frames = [
        [0x01, 0x07, 0x01, 0x00, 0x01, 0x00, 0x01, 0x04], [0x01, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00],
        [0x01, 0x0C, 0x01, 0x03, 0x00, 0x05, 0x00, 0x00], [0x01, 0x01, 0x01, 0x00, 0x00, 0x00, 0x3F, 0x00],
        [0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x3F], [0x00, 0x20, 0x01, 0x00, 0x00, 0x00, 0x20, 0x01],
        [0x05, 0xFE, 0x09, 0x0A, 0x02, 0xFF, 0xC0, 0xC0], [0x02, 0x0F, 0x05, 0x07, 0x01, 0x7B, 0x42, 0x0A],
    ]
    for data in status_frames:
        piper, _ = make_interface(C_PiperInterface_V2)
        piper.ParseCANFrame(frame(0x2A1, data))
        s = piper.GetArmStatus().arm_status
        err = s.err_status
        out.append({"kind": "arm_status", "id": 0x2A1, "data": data, "values": {
            "ctrl_mode": data[0], "ctrl_mode_known": s.ctrl_mode.name != "UNKNOWN",
            "arm_status": data[1], "arm_status_name": s.arm_status.name, "arm_status_known": s.arm_status.name != "UNKNOWN",
            "mode_feed": data[2], "teach_status": data[3], "motion_status": data[4],
            "trajectory_num": s.trajectory_num, "err_code": s.err_code,
            "angle_limit": [bool(getattr(err, "joint_%d_angle_limit" % j)) for j in range(1, 7)],
            "comm_error": [bool(getattr(err, "communication_status_joint_%d" % j)) for j in range(1, 7)],
        }})
    for can_id, data in [(0x2A2, [0x00, 0x01, 0x86, 0xA0, 0xFF, 0xFF, 0x3C, 0xB0]),
                         (0x2A3, [0x00, 0x03, 0x0D, 0x40, 0xFF, 0xFE, 0xA0, 0x70]),
                         (0x2A4, [0x00, 0x00, 0x00, 0x00, 0x00, 0x02, 0xBF, 0x20])]:
        m = raw(can_id, data).arm_end_pose
        names = {0x2A2: ("X_axis", "Y_axis"), 0x2A3: ("Z_axis", "RX_axis"), 0x2A4: ("RY_axis", "RZ_axis")}[can_id]
        out.append({"kind": "end_pose", "id": can_id, "data": data,
                    "values": {"first": getattr(m, names[0]), "second": getattr(m, names[1])}})
    for can_id, data in [(0x2A5, [0x00, 0x01, 0x5F, 0x90, 0xFF, 0xFF, 0x4E, 0x44]),
                         (0x2A6, [0xFF, 0xFE, 0xB0, 0x48, 0x00, 0x01, 0x86, 0x8D]),
                         (0x2A7, [0x80, 0x00, 0x00, 0x00, 0x7F, 0xFF, 0xFF, 0xFF])]:
        m = raw(can_id, data).arm_joint_feedback
        k = 2 * (can_id - 0x2A5) + 1
        out.append({"kind": "joint_feedback", "id": can_id, "data": data, "values": {
            "first": getattr(m, "joint_%d" % k), "second": getattr(m, "joint_%d" % (k + 1))}})
    for data in [[0x00, 0x00, 0x75, 0x30, 0xFF, 0x9C, 0x40, 0x00], [0x00, 0x01, 0x11, 0x70, 0x03, 0xE8, 0xC4, 0x00],
                 [0xFF, 0xFF, 0xFC, 0x18, 0x00, 0x00, 0x3F, 0x00], [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x80, 0x00]]:
        piper, _ = make_interface(C_PiperInterface_V2)
        piper.ParseCANFrame(frame(0x2A8, data))
        g = piper.GetArmGripperMsgs().gripper_state
        f = g.foc_status
        out.append({"kind": "gripper_feedback", "id": 0x2A8, "data": data, "values": {
            "stroke_um": g.grippers_angle, "effort": g.grippers_effort, "status_code": g.status_code,
            "voltage_too_low": f.voltage_too_low, "motor_overheating": f.motor_overheating,
            "driver_overcurrent": f.driver_overcurrent, "driver_overheating": f.driver_overheating,
            "sensor_status": f.sensor_status, "driver_error_status": f.driver_error_status,
            "driver_enable_status": f.driver_enable_status, "homing_status": f.homing_status}})
    for can_id, data in [(0x251, [0xFC, 0x18, 0x01, 0xF4, 0x00, 0x00, 0x04, 0xD2]),
                         (0x253, [0x00, 0x64, 0xFE, 0x0C, 0xFF, 0xFF, 0xFF, 0x38]),
                         (0x254, [0x7F, 0xFF, 0x80, 0x00, 0x00, 0x00, 0x00, 0x01]),
                         (0x256, [0x00, 0x00, 0x0B, 0xB8, 0x80, 0x00, 0x00, 0x00])]:
        piper, _ = make_interface(C_PiperInterface_V2)
        piper.ParseCANFrame(frame(can_id, data))
        m = getattr(piper.GetArmHighSpdInfoMsgs(), "motor_%d" % (can_id - 0x250))
        out.append({"kind": "high_spd", "id": can_id, "data": data, "values": {
            "motor": can_id - 0x250, "speed": m.motor_speed, "current": m.current, "pos": m.pos, "effort": m.effort}})
    for can_id, data in [(0x265, [0x00, 0xF0, 0x00, 0x23, 0x1E, 0x44, 0x01, 0x2C]),
                         (0x261, [0x00, 0xF0, 0xFF, 0xF6, 0xFB, 0x00, 0x00, 0x00]),
                         (0x266, [0xFF, 0xFF, 0x7F, 0xFF, 0x7F, 0xFF, 0xFF, 0xFF])]:
        piper, _ = make_interface(C_PiperInterface_V2)
        piper.ParseCANFrame(frame(can_id, data))
        m = getattr(piper.GetArmLowSpdInfoMsgs(), "motor_%d" % (can_id - 0x260))
        out.append({"kind": "low_spd", "id": can_id, "data": data, "values": {
            "motor": can_id - 0x260, "vol": m.vol, "foc_temp": m.foc_temp, "motor_temp": m.motor_temp,
            "foc_status_code": m.foc_status_code, "bus_current": m.bus_current,
            "enabled": m.foc_status.driver_enable_status, "collision": m.foc_status.collision_status,
            "stall": m.foc_status.stall_status}})
    for data in [[0x01, 0x05, 0xDC, 0xFA, 0x24, 0x0B, 0xB8, 0x00], [0x03, 0x00, 0x00, 0xF9, 0x5C, 0x0B, 0xB8, 0x00]]:
        m = raw(0x473, data).arm_feedback_current_motor_angle_limit_max_spd
        out.append({"kind": "motor_limit_feedback", "id": 0x473, "data": data, "values": {
            "motor": m.motor_num, "max_angle": m.max_angle_limit, "min_angle": m.min_angle_limit,
            "max_speed": m.max_joint_spd}})
    for data in [[0x71, 0x00, 0, 0, 0, 0, 0, 0], [0x75, 0x01, 0, 0, 0, 0, 0, 0]]:
        m = raw(0x476, data).arm_feedback_resp_set_instruction
        out.append({"kind": "instruction_response", "id": 0x476, "data": data, "values": {
            "index": m.instruction_index, "zero_ok": m.is_set_zero_successfully}})
    for data in [[1, 1, 1, 1, 1, 1, 0, 0], [0, 2, 4, 6, 8, 3, 0, 0]]:
        m = raw(0x47B, data).arm_crash_protection_rating_feedback
        out.append({"kind": "crash_protection_feedback", "id": 0x47B, "data": data, "values": {
            "levels": [getattr(m, "joint_%d_protection_level" % j) for j in range(1, 7)]}})
    for chunks in [[b"\x00\x00S-V1.6", b"-3\x00\x00\x00\x00\x00\x00"], [b"HW-V1.0 ", b"S-V1.8-1"], [b"no versi", b"on here."]]:
        piper, _ = make_interface(C_PiperInterface_V2)
        for c in chunks:
            piper.ParseCANFrame(frame(0x4AF, list(c)))
        v = piper.GetPiperFirmwareVersion()
        out.append({"kind": "firmware", "id": 0x4AF, "frames": [list(c) for c in chunks],
                    "values": {"version": v if isinstance(v, str) else None}})
    return out


def filter_vectors(C_PiperInterface_V2):
    """The interface's abnormal-data filter (on by default): which feedback frames it keeps."""
    import can
    out = []

    def i32(v):
        return list((v & 0xFFFFFFFF).to_bytes(4, "big"))

    def case(can_id, first, second, read):
        piper, _ = make_interface(C_PiperInterface_V2)
        assert piper.isFilterAbnormalData()
        data = i32(first) + i32(second) if can_id != 0x2A8 else i32(first) + [0, 0, 0x40, 0]
        piper.ParseCANFrame(can.Message(arbitration_id=can_id, data=bytearray(data), timestamp=1.0))
        out.append({"id": can_id, "data": data, "accepted": read(piper) != 0})

    pose = lambda p: p.GetArmEndPoseMsgs().time_stamp  # noqa: E731
    joints = lambda p: p.GetArmJointMsgs().time_stamp  # noqa: E731
    grip = lambda p: p.GetArmGripperMsgs().time_stamp  # noqa: E731
    for a, b in [(1000000, -1000000), (1000001, 0), (0, -1000001), (2147483647, 0)]:
        case(0x2A2, a, b, pose)
    for a, b in [(1000000, 361000), (-1000001, 0), (0, 361001), (0, -361001), (-1000000, -361000)]:
        case(0x2A3, a, b, pose)
    for a, b in [(361000, -361000), (361001, 0), (0, -361001), (-2147483648, 0)]:
        case(0x2A4, a, b, pose)
    for can_id in (0x2A5, 0x2A6, 0x2A7):
        for a, b in [(3000000, -3000000), (3000001, 0), (0, -3000001), (300001, -300001)]:
            case(can_id, a, b, joints)
    for a in [150000, -150000, 150001, -150001, 70000, 2147483647]:
        case(0x2A8, a, 0, grip)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sdk", required=True, help="a checkout of agilexrobotics/piper_sdk (the folder with piper_sdk/)")
    ap.add_argument("--out", required=True, help="the JSON file to write")
    args = ap.parse_args()
    _, C_PiperInterface_V2, PiperMessage, C_PiperParserV2, PiperSDKVersion = load_sdk(args.sdk)
    doc = {
        "comment": "Generated by tests/tools/piper_sdk_vectors.py from piper_sdk's own code; do not edit by hand.",
        "sdk_version": PiperSDKVersion.PIPER_SDK_CURRENT_VERSION.value,
        "encode": encode_vectors(C_PiperInterface_V2),
        "decode": decode_vectors(C_PiperInterface_V2, PiperMessage, C_PiperParserV2),
        "filter": filter_vectors(C_PiperInterface_V2),
    }
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1, sort_keys=True)
        f.write("\n")
    print("wrote %d encode, %d decode, %d filter vectors (piper_sdk %s) to %s" %
          (len(doc["encode"]), len(doc["decode"]), len(doc["filter"]), doc["sdk_version"], args.out))


if __name__ == "__main__":
    main()
