"""A non-Rust DDS peer: Eclipse Cyclone DDS (PyPI `cyclonedds`) subscribes to the simulated
rover's /odom (DDS topic `rt/odom`, type `nav_msgs::msg::dds_::Odometry_`) through IDL mirrors of
the ROS 2 messages, on loopback only, and prints each sample as a JSON line.

usage: odom_cyclone.py DOMAIN COUNT TIMEOUT_S
exit 0: COUNT samples received; 2: timed out; 3: cyclonedds is not installed.
"""

import json
import os
import sys
import time
from dataclasses import dataclass

DOMAIN, COUNT, TIMEOUT_S = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])

# Loopback only: no multicast, unicast discovery to the local participant ports.
os.environ["CYCLONEDDS_URI"] = (
    "<CycloneDDS><Domain Id='any'><General>"
    "<Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>40</MaxAutoParticipantIndex>"
    "<Peers><Peer address='127.0.0.1'/></Peers></Discovery>"
    "</Domain></CycloneDDS>"
)

try:
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.annotations import final
    from cyclonedds.idl.types import array, float64, int32, uint32
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
except ImportError as e:
    print(
        f"cyclonedds is missing ({e}): python3 -m pip install --break-system-packages cyclonedds==11.0.1",
        file=sys.stderr,
    )
    sys.exit(3)


@final
@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@final
@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@final
@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@final
@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@final
@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@final
@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@final
@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@final
@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@final
@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@final
@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


participant = DomainParticipant(DOMAIN)
topic = Topic(participant, "rt/odom", Odometry)
qos = Qos(
    Policy.Reliability.Reliable(max_blocking_time=100_000_000),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(10),
    # Plain CDR (XCDR1), what ROS 2 and RustDDS speak.
    Policy.DataRepresentation(use_cdrv0_representation=True),
)
reader = DataReader(participant, topic, qos=qos)

got = 0
deadline = time.monotonic() + TIMEOUT_S
while got < COUNT and time.monotonic() < deadline:
    for m in reader.take(N=10):
        if not isinstance(m, Odometry):
            continue
        p = m.pose.pose.position
        q = m.pose.pose.orientation
        print(
            json.dumps(
                {
                    "frame_id": m.header.frame_id,
                    "child_frame_id": m.child_frame_id,
                    "stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                    "position": [p.x, p.y, p.z],
                    "orientation": [q.x, q.y, q.z, q.w],
                    "linear_x": m.twist.twist.linear.x,
                }
            ),
            flush=True,
        )
        got += 1
    time.sleep(0.01)
sys.exit(0 if got >= COUNT else 2)
