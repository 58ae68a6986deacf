//! The ROS 2 messages the node speaks, as serde structs with their fields in IDL order (CDR
//! writes fields in declaration order, with no names), and their CDR encoding for bags.
//!
//! Each type names its ROS 2 package and type ([`RosMessage::TYPE`]); DDS matches topics on
//! `<package>::msg::dds_::<Type>_`, which `ros2-client` derives from that pair.

use byteorder::{BigEndian, LittleEndian};
use serde::de::{DeserializeOwned, SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::Ros2Error;

/// A ROS 2 message type: its package and name (`("geometry_msgs", "Twist")`).
pub trait RosMessage: Serialize + DeserializeOwned + std::fmt::Debug {
    /// Package and type name.
    const TYPE: (&'static str, &'static str);
}

macro_rules! ros_type {
    ($t:ty, $package:literal, $name:literal) => {
        impl RosMessage for $t {
            const TYPE: (&'static str, &'static str) = ($package, $name);
        }
    };
}

/// `builtin_interfaces/Time`: seconds and nanoseconds since the clock's epoch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    /// Whole seconds.
    pub sec: i32,
    /// Nanoseconds, `0..1e9`.
    pub nanosec: u32,
}

impl Time {
    /// The time `seconds` after the epoch, to the nanosecond (saturating at `i32` seconds;
    /// non-finite and negative times become zero).
    pub fn from_secs_f64(seconds: f64) -> Self {
        if !seconds.is_finite() || seconds <= 0.0 {
            return Self::default();
        }
        let whole = seconds.floor().min(i32::MAX as f64);
        let nanosec = (((seconds - whole) * 1e9).round() as u32).min(999_999_999);
        Self {
            sec: whole as i32,
            nanosec,
        }
    }

    /// Seconds since the epoch.
    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// When the data was taken.
    pub stamp: Time,
    /// The frame the data is expressed in.
    pub frame_id: String,
}

/// `std_msgs/String`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    /// The text.
    pub data: String,
}
ros_type!(StringMsg, "std_msgs", "String");

/// `sensor_msgs/Image`: raw pixels, rows of `step` bytes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Stamp and camera frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `mono8`, `16UC1`, `32FC1`, …).
    pub encoding: String,
    /// 1 when multi-byte values are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `height · step` bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_type!(Image, "sensor_msgs", "Image");

/// `sensor_msgs/CompressedImage`: a JPEG or PNG file in a message.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Stamp and camera frame.
    pub header: Header,
    /// `jpeg` or `png`, possibly with the raw encoding before it (`rgb8; jpeg compressed bgr8`).
    pub format: String,
    /// The file's bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}
ros_type!(CompressedImage, "sensor_msgs", "CompressedImage");

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Twist`: velocities in the robot's frame (REP 103: x forward, z up).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    /// `linear.x` is the forward speed, m/s.
    pub linear: Vector3,
    /// `angular.z` is the turn rate, rad/s, positive to the left.
    pub angular: Vector3,
}
ros_type!(Twist, "geometry_msgs", "Twist");

impl Twist {
    /// A planar command: forward `v_mps`, turning `w_radps` (left positive).
    pub fn planar(v_mps: f64, w_radps: f64) -> Self {
        Self {
            linear: Vector3 {
                x: v_mps,
                ..Vector3::default()
            },
            angular: Vector3 {
                z: w_radps,
                ..Vector3::default()
            },
        }
    }
}

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self::from_yaw(0.0)
    }
}

impl Quaternion {
    /// A rotation of `yaw_rad` about z.
    pub fn from_yaw(yaw_rad: f64) -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: (yaw_rad / 2.0).sin(),
            w: (yaw_rad / 2.0).cos(),
        }
    }

    /// The rotation's yaw about z, radians.
    pub fn yaw_rad(&self) -> f64 {
        (2.0 * (self.w * self.z + self.x * self.y))
            .atan2(1.0 - 2.0 * (self.y * self.y + self.z * self.z))
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position, metres.
    pub position: Point,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Stamp and frame.
    pub header: Header,
    /// The pose.
    pub pose: Pose,
}

/// `nav_msgs/Path`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Path {
    /// Stamp and frame of the whole path.
    pub header: Header,
    /// The poses in order.
    pub poses: Vec<PoseStamped>,
}
ros_type!(Path, "nav_msgs", "Path");

/// A 6×6 row-major covariance (`float64[36]`: a fixed array, written without a length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut out = [0.0; 36];
                for (i, slot) in out.iter_mut().enumerate() {
                    *slot = seq
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(out))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    /// The pose.
    pub pose: Pose,
    /// Its covariance.
    pub covariance: Covariance,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    /// The twist.
    pub twist: Twist,
    /// Its covariance.
    pub covariance: Covariance,
}

/// `nav_msgs/Odometry`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    /// Stamp and the fixed frame (`odom`).
    pub header: Header,
    /// The robot's frame (`base_link`).
    pub child_frame_id: String,
    /// The robot's pose in the fixed frame.
    pub pose: PoseWithCovariance,
    /// Its velocity in the robot's frame.
    pub twist: TwistWithCovariance,
}
ros_type!(Odometry, "nav_msgs", "Odometry");

/// `sensor_msgs/LaserScan`: a planar scan, counter-clockwise from `angle_min`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    /// Stamp and the laser's frame.
    pub header: Header,
    /// First beam's angle, rad (0 ahead, positive left).
    pub angle_min: f32,
    /// Last beam's angle, rad.
    pub angle_max: f32,
    /// Between beams, rad.
    pub angle_increment: f32,
    /// Between measurements, s.
    pub time_increment: f32,
    /// Between scans, s.
    pub scan_time: f32,
    /// Shortest valid range, m.
    pub range_min: f32,
    /// Longest valid range, m.
    pub range_max: f32,
    /// Ranges, m (outside `[range_min, range_max]` or non-finite: no return).
    pub ranges: Vec<f32>,
    /// Intensities (may be empty).
    pub intensities: Vec<f32>,
}
ros_type!(LaserScan, "sensor_msgs", "LaserScan");

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether to rectify.
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`: the intrinsics of a (depth) camera.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Stamp and the camera's optical frame.
    pub header: Header,
    /// Rows of the image it describes.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, `equidistant`, ….
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsic matrix, row-major: `fx 0 cx; 0 fy cy; 0 0 1`.
    pub k: [f64; 9],
    /// Rectification rotation, row-major.
    pub r: [f64; 9],
    /// Projection matrix, row-major 3×4.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}
ros_type!(CameraInfo, "sensor_msgs", "CameraInfo");

/// `rosgraph_msgs/Clock`: the simulated time on `/clock`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Clock {
    /// The time.
    pub clock: Time,
}
ros_type!(Clock, "rosgraph_msgs", "Clock");

/// Decodes a serialized message as bags store it: a 4-byte encapsulation header (`00 00`
/// big-endian CDR, `00 01` little-endian CDR, then two option bytes) and the CDR body.
/// Errors name the type and what was wrong (a truncated body, an unknown encapsulation).
pub fn decode_cdr<T: RosMessage>(bytes: &[u8]) -> Result<T, Ros2Error> {
    let name = || format!("{}/{}", T::TYPE.0, T::TYPE.1);
    let Some((head, body)) = bytes.split_first_chunk::<4>() else {
        return Err(Ros2Error::Decode {
            message: name(),
            reason: format!(
                "{} bytes, shorter than the 4-byte encapsulation header",
                bytes.len()
            ),
        });
    };
    let decoded = match (head[0], head[1]) {
        (0, 0) => cdr_encoding::from_bytes::<T, BigEndian>(body),
        (0, 1) => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        (a, b) => {
            return Err(Ros2Error::Decode {
                message: name(),
                reason: format!(
                    "encapsulation {a:02x} {b:02x} is not plain CDR (00 00 or 00 01; XCDR2 is not read)"
                ),
            });
        }
    };
    decoded.map(|(m, _)| m).map_err(|e| Ros2Error::Decode {
        message: name(),
        reason: e.to_string(),
    })
}

/// Encodes a message as [`decode_cdr`] reads it: little-endian CDR behind `00 01 00 00`.
pub fn encode_cdr<T: RosMessage>(message: &T) -> Result<Vec<u8>, Ros2Error> {
    let body = cdr_encoding::to_vec::<T, LittleEndian>(message).map_err(|e| Ros2Error::Decode {
        message: format!("{}/{}", T::TYPE.0, T::TYPE.1),
        reason: format!("cannot encode: {e}"),
    })?;
    let mut out = vec![0, 1, 0, 0];
    out.extend_from_slice(&body);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_twist_is_six_little_endian_doubles_behind_the_header() {
        let bytes = encode_cdr(&Twist::planar(0.25, -0.5)).expect("encodes");
        let mut want = vec![0u8, 1, 0, 0];
        for v in [0.25f64, 0.0, 0.0, 0.0, 0.0, -0.5] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(bytes, want);
        assert_eq!(
            decode_cdr::<Twist>(&bytes).expect("decodes"),
            Twist::planar(0.25, -0.5)
        );
    }

    #[test]
    fn an_image_is_laid_out_as_the_idl_says() {
        let image = Image {
            header: Header {
                stamp: Time { sec: 7, nanosec: 5 },
                frame_id: "cam".into(),
            },
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        let bytes = encode_cdr(&image).expect("encodes");
        // Offsets count from the end of the encapsulation header; strings are a u32 length
        // (with the NUL) then the bytes and the NUL; u32s align to 4.
        let mut want = vec![0u8, 1, 0, 0];
        want.extend_from_slice(&7i32.to_le_bytes());
        want.extend_from_slice(&5u32.to_le_bytes());
        want.extend_from_slice(&4u32.to_le_bytes());
        want.extend_from_slice(b"cam\0");
        want.extend_from_slice(&1u32.to_le_bytes());
        want.extend_from_slice(&2u32.to_le_bytes());
        want.extend_from_slice(&5u32.to_le_bytes());
        want.extend_from_slice(b"rgb8\0");
        want.push(0); // is_bigendian at offset 33
        want.extend_from_slice(&[0, 0]); // align step to 36
        want.extend_from_slice(&6u32.to_le_bytes());
        want.extend_from_slice(&6u32.to_le_bytes());
        want.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        assert_eq!(bytes, want);
        assert_eq!(decode_cdr::<Image>(&bytes).expect("decodes"), image);
    }

    #[test]
    fn big_endian_bodies_decode_and_bad_ones_are_named() {
        let mut be = vec![0u8, 0, 0, 0];
        for v in [1.0f64, 0.0, 0.0, 0.0, 0.0, 2.0] {
            be.extend_from_slice(&v.to_be_bytes());
        }
        assert_eq!(
            decode_cdr::<Twist>(&be).expect("big-endian"),
            Twist::planar(1.0, 2.0)
        );
        let short = decode_cdr::<Twist>(&be[..20]).expect_err("truncated");
        assert!(short.to_string().contains("geometry_msgs/Twist"), "{short}");
        let xcdr2 = decode_cdr::<Twist>(&[0, 7, 0, 0]).expect_err("XCDR2");
        assert!(xcdr2.to_string().contains("00 07"), "{xcdr2}");
        // A length that claims more bytes than follow is refused, not allocated.
        let mut huge = vec![0u8, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        huge.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_cdr::<Image>(&huge).is_err());
    }

    #[test]
    fn odometry_keeps_its_fixed_arrays_and_yaw() {
        let mut odom = Odometry {
            child_frame_id: "base_link".into(),
            ..Odometry::default()
        };
        odom.pose.pose.orientation = Quaternion::from_yaw(1.2);
        odom.pose.covariance.0[35] = 0.5;
        let bytes = encode_cdr(&odom).expect("encodes");
        // header (8 + 4 + 1 → 16 aligned) + child frame (4 + 10 → 30, aligned to 32) + 7
        // doubles + 36 + 6 + 36 doubles.
        assert_eq!(bytes.len(), 4 + 32 + 8 * (7 + 36 + 6 + 36));
        let back = decode_cdr::<Odometry>(&bytes).expect("decodes");
        assert_eq!(back, odom);
        assert!((back.pose.pose.orientation.yaw_rad() - 1.2).abs() < 1e-12);
    }

    #[test]
    fn times_convert_to_the_nanosecond() {
        let t = Time::from_secs_f64(12.25);
        assert_eq!(
            t,
            Time {
                sec: 12,
                nanosec: 250_000_000
            }
        );
        assert_eq!(t.as_secs_f64(), 12.25);
        assert_eq!(Time::from_secs_f64(f64::NAN), Time::default());
    }
}
