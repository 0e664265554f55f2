"""A fake UR driver on Eclipse Cyclone DDS (PyPI `cyclonedds`), with ROS 2 topic and type names.

It stands in for Universal_Robots_ROS2_Driver running under rmw_cyclonedds_cpp, so the bridge's
DDS side is tested against a DDS implementation that is not its own (drivers/ur3/tests/bridge_dds.rs
runs it inside a loopback-only network namespace). It publishes /joint_states (sorted by name, as
joint_state_broadcaster does) at 500 Hz, speed scaling, the latched robot mode / safety mode /
program running, two cameras' images and camera info; it integrates the position commands from
/forward_position_controller/commands into its joints; and it serves the
/io_and_status_controller/set_io service the way rmw_cyclonedds_cpp does (a request header of the
client's 64-bit id and a sequence number in front of the request, echoed in front of the reply).

Control on stdin, one command per line: `program 0|1`, `safety N`, `mode N`, `joints 0|1`,
`report`, `quit`. It prints `ready` once its entities exist, `set_io FUN PIN STATE` per service
call, and for `report` one line `report COMMANDS BAD Q0 .. Q5`.
"""

import sys
import threading
import time
from dataclasses import dataclass

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int8, int32, int64, sequence, uint8, uint32, uint64
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: sequence[str]
    position: sequence[float64]
    velocity: sequence[float64]
    effort: sequence[float64]


@dataclass
class Float64(IdlStruct, typename="std_msgs::msg::dds_::Float64_"):
    data: float64


@dataclass
class Bool(IdlStruct, typename="std_msgs::msg::dds_::Bool_"):
    data: bool


@dataclass
class RobotMode(IdlStruct, typename="ur_dashboard_msgs::msg::dds_::RobotMode_"):
    mode: int8


@dataclass
class SafetyMode(IdlStruct, typename="ur_dashboard_msgs::msg::dds_::SafetyMode_"):
    mode: uint8


@dataclass
class MultiArrayDimension(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str
    size: uint32
    stride: uint32


@dataclass
class MultiArrayLayout(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
class Float64MultiArray(IdlStruct, typename="std_msgs::msg::dds_::Float64MultiArray_"):
    layout: MultiArrayLayout
    data: sequence[float64]


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


# rmw_cyclonedds_cpp puts this header in front of every request and reply of a service
# (`cdds_request_header_t`: the client's 64-bit id and a sequence number).
@dataclass
class SetIoRequest(IdlStruct, typename="ur_msgs::srv::dds_::SetIO_Request_"):
    client_guid: uint64
    sequence: int64
    fun: int8
    pin: int8
    state: float32


@dataclass
class SetIoResponse(IdlStruct, typename="ur_msgs::srv::dds_::SetIO_Response_"):
    client_guid: uint64
    sequence: int64
    success: bool


JOINTS = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
]
HOME = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
RATE_HZ = 500.0
MAX_SPEED_RAD_S = 3.0


def qos(reliable, transient_local, depth):
    policies = [
        Policy.History.KeepLast(depth),
        Policy.Durability.TransientLocal if transient_local else Policy.Durability.Volatile,
        # Plain CDR (XCDR1), as rmw_cyclonedds_cpp writes ROS 2 messages.
        Policy.DataRepresentation(use_cdrv0_representation=True),
    ]
    if reliable:
        policies.append(Policy.Reliability.Reliable(duration(seconds=1)))
    else:
        policies.append(Policy.Reliability.BestEffort)
    return Qos(*policies)


def main():
    home = [float(v) for v in sys.argv[1:7]] if len(sys.argv) >= 7 else HOME
    dp = DomainParticipant(0)

    def writer(name, cls, q):
        return DataWriter(dp, Topic(dp, "rt" + name, cls), qos=q)

    def reader(name, cls, q):
        return DataReader(dp, Topic(dp, "rt" + name, cls), qos=q)

    stream = qos(True, False, 1)
    latched = qos(True, True, 1)
    joint_states = writer("/joint_states", JointState, stream)
    speed = writer("/speed_scaling_state_broadcaster/speed_scaling", Float64, stream)
    robot_mode = writer("/io_and_status_controller/robot_mode", RobotMode, latched)
    safety_mode = writer("/io_and_status_controller/safety_mode", SafetyMode, latched)
    program = writer("/io_and_status_controller/robot_program_running", Bool, latched)
    commands = reader("/forward_position_controller/commands", Float64MultiArray, qos(True, False, 8))
    cameras = [
        (
            writer(f"/camera/{c}/color/image_raw", Image, qos(False, False, 2)),
            writer(f"/camera/{c}/color/camera_info", CameraInfo, qos(False, False, 2)),
        )
        for c in ("front", "wrist")
    ]
    service_qos = qos(True, False, 4)
    set_io_requests = DataReader(
        dp, Topic(dp, "rq/io_and_status_controller/set_ioRequest", SetIoRequest), qos=service_qos
    )
    set_io_replies = DataWriter(
        dp, Topic(dp, "rr/io_and_status_controller/set_ioReply", SetIoResponse), qos=service_qos
    )

    lock = threading.Lock()
    state = {"program": True, "safety": 1, "mode": 7, "joints": True, "quit": False}
    log = {"commands": 0, "bad": 0}

    def control():
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            with lock:
                if words[0] == "quit":
                    state["quit"] = True
                    return
                if words[0] == "report":
                    print("report", log["commands"], log["bad"], *q, flush=True)
                elif words[0] in ("program", "joints"):
                    state[words[0]] = words[1] == "1"
                elif words[0] in ("safety", "mode"):
                    state[words[0]] = int(words[1])
        with lock:
            state["quit"] = True

    q = list(home)
    target = None
    published = None
    threading.Thread(target=control, daemon=True).start()
    print("ready", flush=True)
    start = time.monotonic()
    tick = 0
    dt = 1.0 / RATE_HZ
    while True:
        with lock:
            if state["quit"]:
                break
            gates = (state["mode"], state["safety"], state["program"])
            publish_joints = state["joints"]
            if published != gates:
                robot_mode.write(RobotMode(mode=gates[0]))
                safety_mode.write(SafetyMode(mode=gates[1]))
                program.write(Bool(data=gates[2]))
                published = gates
            for msg in commands.take(N=64):
                if len(msg.data) != 6 or any(v != v or abs(v) == float("inf") for v in msg.data):
                    log["bad"] += 1
                    continue
                log["commands"] += 1
                target = list(msg.data)
            for request in set_io_requests.take(N=16):
                print("set_io", request.fun, request.pin, request.state, flush=True)
                set_io_replies.write(
                    SetIoResponse(client_guid=request.client_guid, sequence=request.sequence, success=True)
                )
            if target is not None:
                step = MAX_SPEED_RAD_S * dt
                q = [qi + max(-step, min(step, ti - qi)) for qi, ti in zip(q, target)]
        elapsed = time.monotonic() - start
        stamp = Time(sec=int(elapsed), nanosec=int((elapsed % 1.0) * 1e9))
        if publish_joints:
            order = sorted(range(6), key=lambda i: JOINTS[i])
            joint_states.write(
                JointState(
                    header=Header(stamp=stamp, frame_id=""),
                    name=[JOINTS[i] for i in order],
                    position=[q[i] for i in order],
                    velocity=[0.0] * 6,
                    effort=[0.0] * 6,
                )
            )
        if tick % 10 == 0:
            speed.write(Float64(data=1.0))
        if tick % 16 == 0:
            header = Header(stamp=stamp, frame_id="camera_color_optical_frame")
            w, h = 64, 48
            for image, info in cameras:
                image.write(
                    Image(
                        header=header,
                        height=h,
                        width=w,
                        encoding="bgr8",
                        is_bigendian=0,
                        step=w * 3,
                        data=bytes([1, 2, 3]) * (w * h),
                    )
                )
                info.write(
                    CameraInfo(
                        header=header,
                        height=h,
                        width=w,
                        distortion_model="plumb_bob",
                        d=[0.0] * 5,
                        k=[50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0],
                        r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                        p=[50.0, 0.0, 32.0, 0.0, 0.0, 50.0, 24.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                        binning_x=0,
                        binning_y=0,
                        roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                    )
                )
        tick += 1
        wait = start + tick * dt - time.monotonic()
        if wait > 0:
            time.sleep(wait)


if __name__ == "__main__":
    main()
