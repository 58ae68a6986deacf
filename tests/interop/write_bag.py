"""Writes a rosbag2 MCAP file with `rosbags` (PyPI), an independent rosbag2 writer: frames on
/camera/image_raw (sensor_msgs/msg/Image, rgb8) and /camera/compressed (CompressedImage,
png), stamped 0.1 s apart from t = 100 s. Usage: write_bag.py OUT_DIR IMAGE.rgb WIDTH HEIGHT
FRAMES PNG_FILE
"""

import sys

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore


def main():
    out, image_file, width, height, frames, png_file = sys.argv[1:7]
    width, height, frames = int(width), int(height), int(frames)
    pixels = np.frombuffer(open(image_file, "rb").read(), dtype=np.uint8)
    png = np.frombuffer(open(png_file, "rb").read(), dtype=np.uint8)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    CompressedImage = ts.types["sensor_msgs/msg/CompressedImage"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        raw = w.add_connection("/camera/image_raw", Image.__msgtype__, typestore=ts)
        comp = w.add_connection("/camera/compressed", CompressedImage.__msgtype__, typestore=ts)
        for k in range(frames):
            t_ns = 100_000_000_000 + k * 100_000_000
            header = Header(stamp=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id="camera")
            img = Image(header=header, height=height, width=width, encoding="rgb8", is_bigendian=0, step=width * 3, data=pixels)
            w.write(raw, t_ns, ts.serialize_cdr(img, Image.__msgtype__))
            c = CompressedImage(header=header, format="png", data=png)
            w.write(comp, t_ns, ts.serialize_cdr(c, CompressedImage.__msgtype__))


if __name__ == "__main__":
    main()
