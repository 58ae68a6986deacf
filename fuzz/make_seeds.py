"""Writes the seed inputs of fuzz/corpus/ that no fixture provides (run once; the files are
committed). A minimal torch.save checkpoint is written without torch: the pickle names
torch's globals through stand-in modules, as the official checkpoints name them."""
import io, json, pickle, struct, sys, types, zipfile, zlib
from pathlib import Path

root = Path(__file__).parent / "corpus"
fixtures = Path(__file__).parent / ".." / ".." / "shared" / "fixtures"

def put(target, name, data):
    d = root / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)

# .pth: {"w": tensor 2x3 float32, "b": half tensor 3, "v": strided view}
torch = types.ModuleType("torch"); utils = types.ModuleType("torch._utils")
sys.modules["torch"] = torch; sys.modules["torch._utils"] = utils
class FloatStorage: pass
class HalfStorage: pass
def _rebuild_tensor_v2(*a): pass
for c in (FloatStorage, HalfStorage): c.__module__ = "torch"; setattr(torch, c.__name__, c)
_rebuild_tensor_v2.__module__ = "torch._utils"; utils._rebuild_tensor_v2 = _rebuild_tensor_v2
class Tensor:
    def __init__(self, storage, cls, n, offset, size, stride):
        self.args = (storage, cls, n, offset, size, stride)
    def __reduce__(self):
        s, cls, n, offset, size, stride = self.args
        return (_rebuild_tensor_v2, (("storage", cls, s, "cpu", n), offset, size, stride, False, {}))
class P(pickle.Pickler):
    def persistent_id(self, obj):
        return obj if isinstance(obj, tuple) and obj and obj[0] == "storage" else None
state = {"w": Tensor("0", FloatStorage, 6, 0, (2, 3), (3, 1)),
         "b": Tensor("1", HalfStorage, 3, 0, (3,), (1,)),
         "v": Tensor("0", FloatStorage, 6, 1, (2, 2), (1, 3))}
buf = io.BytesIO(); P(buf, protocol=2).dump(state)
z = io.BytesIO()
with zipfile.ZipFile(z, "w", zipfile.ZIP_STORED) as f:
    f.writestr("archive/data.pkl", buf.getvalue())
    f.writestr("archive/byteorder", "little")
    f.writestr("archive/data/0", struct.pack("<6f", 1, 2, 3, 4, 5, 6))
    f.writestr("archive/data/1", struct.pack("<3e", 0.5, -1, 2))
    f.writestr("archive/version", "3\n")
put("pth", "tiny.pth", z.getvalue())
put("pickle", "state_dict.pkl", buf.getvalue())
put("pickle", "plain.pkl", pickle.dumps({"a": [1, 2.5, "x", None, True], "b": (b"\x00", {})}, protocol=4))
for p in sorted((fixtures / "official_dataset").rglob("*.pkl")):
    put("official_frame", f"{p.parent.parent.name}_{p.name}", p.read_bytes())
    put("pickle", f"{p.parent.parent.name}_{p.name}", p.read_bytes())

# safetensors: a native-bundle-like file (config metadata) and a plain one.
def safetensors(tensors, meta):
    header, off, blobs = {}, 0, b""
    for k, (dtype, shape, data) in tensors.items():
        header[k] = {"dtype": dtype, "shape": shape, "data_offsets": [off, off + len(data)]}
        off += len(data); blobs += data
    if meta: header["__metadata__"] = meta
    h = json.dumps(header).encode(); h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + blobs
put("safetensors", "plain.safetensors", safetensors(
    {"a": ("F32", [2, 2], struct.pack("<4f", 1, -2, 0.5, 8)), "b": ("F16", [3], struct.pack("<3e", 1, 2, 3)),
     "c": ("BF16", [1], b"\x80\x3f"), "d": ("F64", [1], struct.pack("<d", 3.25))}, None))
# The shipped bundle's metadata (its configs) over one small tensor.
with open(Path(__file__).parent / ".." / "weights" / "tiny.safetensors", "rb") as f:
    n = struct.unpack("<Q", f.read(8))[0]
    meta = json.loads(f.read(n))["__metadata__"]
put("safetensors", "bundle.safetensors", safetensors(
    {"head.weight": ("F32", [1, 2], struct.pack("<2f", 1, 2))}, meta))

# records: first byte picks the parser (0 label line, 1 camera.json, 2 walk.json, 3 run file).
camera = {"model": "pinhole", "width": 96, "height": 96, "fx": 48.0, "fy": 48.0, "cx": 48.0, "cy": 48.0,
          "k": [0.0, 0.0, 0.0, 0.0], "max_theta_rad": 1.6, "height_m": 0.5, "pitch_down_deg": 0.0, "depth": "range"}
fisheye = dict(camera, model="fisheye", k=[0.01, -0.002, 0.0, 0.0], depth="axis_z")
line = {"version": 1, "sequence": "w0", "index": 3, "image": "frames/w0/00000003.jpg", "sha256": "00" * 32,
        "camera": camera, "objects": [{"bbox": [1, 5, 2, 9], "pose_median": [0.1, 0.2, 2.0], "description": "red chair",
        "prompts": ["go to the red chair"], "teacher": [[1.0, 0.0], [2.0, 0.1]], "area_px": 12, "score": 0.9, "instance": 4}],
        "sources": {"segment": "s", "describe": "d", "instruct": "i", "depth": "z", "teacher": "t"}}
walk = {"schema": "lelan-sim-walk/1", "seed": 3, "split": "train", "scene": "home", "carrier": "robot",
        "camera": fisheye, "interval_s": 0.7, "frames": 60}
put("records", "label_line.json", b"\x00" + json.dumps(line).encode())
put("records", "camera.json", b"\x01" + json.dumps(camera).encode())
put("records", "fisheye.json", b"\x01" + json.dumps(fisheye).encode())
put("records", "walk.json", b"\x02" + json.dumps(walk).encode())
for p in sorted((Path(__file__).parent / ".." / "weights").glob("*.toml")):
    put("records", p.name, b"\x03" + p.read_bytes())

# COCO RLE: 4 bytes of claimed size (height, width as u16 LE), then the string.
def rle_string(counts):
    s = ""
    for i, x in enumerate(counts):
        if i > 2: x -= counts[i - 2]
        more = True
        while more:
            c = x & 0x1f; x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more: c |= 0x20
            s += chr(c + 48)
    return s.encode()
put("rle", "4x5.rle", struct.pack("<HH", 4, 5) + rle_string([3, 4, 6, 2, 5]))
put("rle", "big_runs.rle", struct.pack("<HH", 480, 640) + rle_string([100000, 200000, 7200]))

# Tokenizer: prompts, phrasing outside the templates, odd text.
for i, t in enumerate(["go to the white and grey chair", "Please navigate over to the RED   chair!!",
                       "va à la chaise", "&amp; go &lt;now&gt;", "椅子に行って", "🙂 go to the 🪑", ""]):
    put("tokenizer", f"prompt{i}.txt", t.encode())
put("tokenizer", "invalid_utf8.txt", b"go to the \xff\xfe chair")

# .npy: float32, float64, uint16 arrays.
def npy(descr, shape, data):
    h = "{'descr': '%s', 'fortran_order': False, 'shape': %s, }" % (descr, str(shape))
    h += " " * (-(len(h) + 11) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h.encode() + data
put("npy", "f4.npy", npy("<f4", (2, 3), struct.pack("<6f", 0.5, 1, 2, 3, 4, 5)))
put("npy", "f8.npy", npy("<f8", (1, 2), struct.pack("<2d", 1.5, 2.5)))
put("npy", "u2.npy", npy("<u2", (2, 2), struct.pack("<4H", 1, 2, 3, 65535)))

# 16-bit PNG (greyscale, 3x2).
def png16(w, h, values):
    raw = b"".join(b"\x00" + struct.pack(">%dH" % w, *values[r * w:(r + 1) * w]) for r in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
put("png16", "3x2.png", png16(3, 2, [0, 1, 2, 1000, 65535, 7]))

# Regressions: inputs that broke a reader before it was fixed (replayed by the tests too).
def regression(target, name, data):
    d = Path(__file__).parent / "regressions" / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)

# A broadcast view claiming 10^12 values of a one-float storage: 4 TB allocated up front.
buf = io.BytesIO()
P(buf, protocol=2).dump({"w": Tensor("0", FloatStorage, 1, 0, (10**12,), (0,))})
z = io.BytesIO()
with zipfile.ZipFile(z, "w", zipfile.ZIP_STORED) as f:
    f.writestr("archive/data.pkl", buf.getvalue())
    f.writestr("archive/data/0", struct.pack("<f", 1))
regression("pth", "broadcast_terabytes.pth", z.getvalue())
# A 65535 x 65535 mask claimed by one run: 4.3 GB of mask from 11 bytes.
regression("rle", "huge_mask.rle", struct.pack("<HH", 65535, 65535) + rle_string([65535 * 65535]))
# A count of 20 continuation groups: shifts past 64 bits.
regression("rle", "endless_count.rle", struct.pack("<HH", 1, 1) + b"o" * 20 + b"0")
# A shape whose byte count overflows usize.
regression("npy", "overflowing_shape.npy", npy("<f4", (2**62, 4), b"\x00" * 16))

# ROS 2 messages and bags (needs `rosbags`, as in target/interop-venv): CDR bodies serialised
# by rosbags, behind the target's selector byte (0 Image, 1 CompressedImage, 2 Twist,
# 3 LaserScan, 4 Odometry, 5 Path, 6 String; the high bit keeps the encapsulation header).
try:
    import numpy as np
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
except ImportError:
    print("rosbags not installed: ros2_msg and mcap_bag seeds not written")
    sys.exit(0)
ts = get_typestore(Stores.ROS2_HUMBLE)
T = ts.types
def cdr(msg):
    return bytes(ts.serialize_cdr(msg, msg.__msgtype__))
hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id="cam")
img = T["sensor_msgs/msg/Image"](header=hdr, height=2, width=3, encoding="rgb8", is_bigendian=0, step=9,
                                 data=np.arange(18, dtype=np.uint8))
depth = T["sensor_msgs/msg/Image"](header=hdr, height=2, width=2, encoding="32FC1", is_bigendian=0, step=8,
                                   data=np.frombuffer(struct.pack("<4f", 1.0, 2.5, float("nan"), 0.2), dtype=np.uint8))
png = bytes.fromhex("89504e470d0a1a0a0000000d49484452000000010000000108020000009077"
                    "53de0000000c4944415408d763f8cfc000000301010018dd8db00000000049454e44ae426082")
comp = T["sensor_msgs/msg/CompressedImage"](header=hdr, format="png", data=np.frombuffer(png, dtype=np.uint8))
v3 = T["geometry_msgs/msg/Vector3"]
twist = T["geometry_msgs/msg/Twist"](linear=v3(x=0.2, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=-0.4))
scan = T["sensor_msgs/msg/LaserScan"](header=hdr, angle_min=-1.0, angle_max=1.0, angle_increment=1.0,
                                      time_increment=0.0, scan_time=0.1, range_min=0.1, range_max=5.0,
                                      ranges=np.array([1.0, float("inf"), 2.0], dtype=np.float32),
                                      intensities=np.array([], dtype=np.float32))
P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
pose = T["geometry_msgs/msg/Pose"](position=P(x=1.0, y=2.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0))
cov = np.zeros(36, dtype=np.float64)
odom = T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id="base_link",
                                  pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                                  twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))
path = T["nav_msgs/msg/Path"](header=hdr, poses=[T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=pose)] * 2)
string = T["std_msgs/msg/String"](data="go to the red chair")
for sel, name, m in [(0, "image", img), (0, "depth", depth), (1, "compressed", comp), (2, "twist", twist),
                     (3, "scan", scan), (4, "odometry", odom), (5, "path", path), (6, "string", string)]:
    body = cdr(m)
    put("ros2_msg", f"{name}.bin", bytes([sel]) + body[4:])
    put("ros2_msg", f"{name}_header.bin", bytes([sel | 0x80]) + body)
import tempfile
with tempfile.TemporaryDirectory() as d:
    out = Path(d) / "bag"
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c_img = w.add_connection("/camera/image_raw", img.__msgtype__, typestore=ts)
        c_comp = w.add_connection("/camera/compressed", comp.__msgtype__, typestore=ts)
        c_depth = w.add_connection("/camera/depth", depth.__msgtype__, typestore=ts)
        for k in range(2):
            w.write(c_img, 1000 + k, cdr(img))
            w.write(c_comp, 1000 + k, cdr(comp))
            w.write(c_depth, 1000 + k, cdr(depth))
    put("mcap_bag", "rosbags.mcap", next(out.glob("*.mcap")).read_bytes())
