"""An independent ROS 2 peer for `lelan ros2`: Eclipse Cyclone DDS (PyPI `cyclonedds`).

Publishes sensor_msgs/Image frames and a std_msgs/String prompt on the node's topics, reads
geometry_msgs/Twist and nav_msgs/Path back, and prints one JSON line with what it read.
Types are written here from the ROS 2 IDL (final structs, plain CDR), so nothing of this
peer comes from lelan-rs. Usage: cyclone_peer.py DOMAIN IMAGE.rgb WIDTH HEIGHT PROMPT SECONDS
"""

import json
import sys
import time
from dataclasses import dataclass

from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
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
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class Path(IdlStruct, typename="nav_msgs::msg::dds_::Path_"):
    header: Header
    poses: sequence[PoseStamped]


def main():
    domain, image_file, width, height, prompt, seconds = sys.argv[1:7]
    width, height, seconds = int(width), int(height), float(seconds)
    pixels = open(image_file, "rb").read()
    assert len(pixels) == width * height * 3, "rgb8 bytes"
    dp = DomainParticipant(int(domain))
    reliable = Qos(
        Policy.Reliability.Reliable(duration(milliseconds=100)),
        Policy.History.KeepLast(10),
    )
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1))
    images = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=best_effort)
    prompts = DataWriter(dp, Topic(dp, "rt/lelan/prompt", String), qos=reliable)
    twists = DataReader(dp, Topic(dp, "rt/cmd_vel", Twist), qos=reliable)
    paths = DataReader(dp, Topic(dp, "rt/lelan/path", Path), qos=reliable)
    statuses = DataReader(dp, Topic(dp, "rt/lelan/status", String), qos=reliable)
    got_twists, got_paths, got_status = [], [], []
    start = time.time()
    last_prompt = 0.0
    while time.time() - start < seconds:
        now = time.time()
        # The prompt, again until the node says it has it (discovery may lag).
        if not any(s.startswith("prompt: ") for s in got_status) and now - last_prompt > 0.3:
            prompts.write(String(data=prompt))
            last_prompt = now
        sec = int(now)
        images.write(
            Image(
                header=Header(stamp=Time(sec=sec, nanosec=int((now - sec) * 1e9)), frame_id="camera"),
                height=height,
                width=width,
                encoding="rgb8",
                is_bigendian=0,
                step=width * 3,
                data=list(pixels),
            )
        )
        for t in twists.take(N=100):
            got_twists.append([t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z])
        for p in paths.take(N=100):
            got_paths.append(
                {
                    "frame_id": p.header.frame_id,
                    "points": [[q.pose.position.x, q.pose.position.y] for q in p.poses],
                }
            )
        for s in statuses.take(N=100):
            got_status.append(s.data)
        moving = [t for t in got_twists if t[0] != 0.0 or t[5] != 0.0]
        if len(moving) >= 3 and got_paths:
            break
        time.sleep(0.1)
    print(json.dumps({"twists": got_twists, "paths": got_paths[-1:], "status": got_status[-20:]}))


if __name__ == "__main__":
    main()
