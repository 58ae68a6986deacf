//! rosbag2 recordings in MCAP (the default storage since Iron): the topics they hold and the
//! camera frames of one topic, decoded from CDR.
//!
//! The whole file is read into memory. A file that does not end with MCAP's closing magic is
//! refused as truncated, with how far it reaches; a message that does not decode names its
//! topic, its number on that topic and its log time.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma, RgbImage};
use mcap::read::Options;

use crate::Ros2Error;
use crate::convert::{compressed_to_rgb, image_to_rgb};
use crate::msg::{CompressedImage, Image, decode_cdr};

/// A topic of a bag.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BagTopic {
    /// Its name.
    pub name: String,
    /// The schema's name (`sensor_msgs/msg/Image`).
    pub schema: String,
    /// The message encoding (`cdr`).
    pub encoding: String,
    /// Messages on it.
    pub messages: usize,
}

/// One camera frame of a bag.
#[derive(Debug, Clone)]
pub struct BagFrame {
    /// Its number on the topic, from 0.
    pub index: usize,
    /// The header's stamp, seconds.
    pub stamp_s: f64,
    /// The pixels.
    pub rgb: RgbImage,
}

/// An MCAP file in memory.
pub struct Bag {
    path: PathBuf,
    bytes: Vec<u8>,
}

impl Bag {
    /// Reads `path`; a file without MCAP's magic at both ends is refused.
    pub fn open(path: &Path) -> Result<Self, Ros2Error> {
        let bytes = std::fs::read(path).map_err(|e| Ros2Error::Bag {
            path: path.to_path_buf(),
            reason: format!("cannot read: {e}"),
        })?;
        Self::from_bytes(path, bytes)
    }

    /// A bag from bytes already read (`path` names it in errors).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self, Ros2Error> {
        let bag = Self {
            path: path.to_path_buf(),
            bytes,
        };
        const MAGIC: &[u8] = b"\x89MCAP0\r\n";
        if !bag.bytes.starts_with(MAGIC) {
            return Err(bag.error("not an MCAP file (no MCAP magic at byte 0)".into()));
        }
        if bag.bytes.len() < 2 * MAGIC.len() || !bag.bytes.ends_with(MAGIC) {
            let readable = bag.count_readable();
            return Err(bag.error(format!(
                "truncated: the file ends at byte {} without MCAP's closing magic ({readable} complete messages before the cut)",
                bag.bytes.len()
            )));
        }
        Ok(bag)
    }

    fn error(&self, reason: String) -> Ros2Error {
        Ros2Error::Bag {
            path: self.path.clone(),
            reason,
        }
    }

    fn count_readable(&self) -> usize {
        let count = || {
            Ok(
                match mcap::MessageStream::new_with_options(
                    &self.bytes,
                    Options::IgnoreEndMagic.into(),
                ) {
                    Ok(stream) => stream.take_while(|m| m.is_ok()).count(),
                    Err(_) => 0,
                },
            )
        };
        self.guarded(count).unwrap_or(0)
    }

    /// Runs the `mcap` reader, turning a panic inside it into an error: on malformed chunk
    /// lengths it subtracts past zero, which panics where overflow checks are on (debug
    /// builds; found by the `mcap_bag` fuzz target).
    fn guarded<T>(&self, read: impl FnOnce() -> Result<T, Ros2Error>) -> Result<T, Ros2Error> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)).unwrap_or_else(|panic| {
            let why = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(self.error(format!("malformed MCAP: the reader failed ({why})")))
        })
    }

    fn stream(&self) -> Result<mcap::MessageStream<'_>, Ros2Error> {
        mcap::MessageStream::new(&self.bytes).map_err(|e| self.error(format!("cannot read: {e}")))
    }

    /// The topics with their schemas and message counts, by name.
    pub fn topics(&self) -> Result<Vec<BagTopic>, Ros2Error> {
        self.guarded(|| self.read_topics())
    }

    fn read_topics(&self) -> Result<Vec<BagTopic>, Ros2Error> {
        let mut topics: BTreeMap<String, BagTopic> = BTreeMap::new();
        for (n, m) in self.stream()?.enumerate() {
            let m = m.map_err(|e| self.error(format!("message {n} of the file: {e}")))?;
            topics
                .entry(m.channel.topic.clone())
                .or_insert_with(|| BagTopic {
                    name: m.channel.topic.clone(),
                    schema: schema_name(&m.channel),
                    encoding: m.channel.message_encoding.clone(),
                    messages: 0,
                })
                .messages += 1;
        }
        Ok(topics.into_values().collect())
    }

    /// Calls `each` with every message on `topic` in file order: its number on the topic, its
    /// schema name, its log time and its CDR bytes. A topic the bag lacks is an error listing
    /// the ones it has; `each`'s errors come back named by topic, number and log time.
    fn for_each_message(
        &self,
        topic: &str,
        mut each: impl FnMut(usize, &str, &[u8]) -> Result<(), Ros2Error>,
    ) -> Result<usize, Ros2Error> {
        let messages = self.guarded(|| self.messages_on(topic))?;
        if messages.is_empty() {
            let names: Vec<String> = self
                .topics()?
                .into_iter()
                .map(|t| format!("{} ({})", t.name, t.schema))
                .collect();
            return Err(self.error(format!(
                "no topic {topic}; the bag holds: {}",
                if names.is_empty() {
                    "no messages".to_string()
                } else {
                    names.join(", ")
                }
            )));
        }
        for (index, m) in messages.iter().enumerate() {
            let at = |reason: String| {
                self.error(format!(
                    "topic {topic}, message {index} (log time {} ns): {reason}",
                    m.log_time_ns
                ))
            };
            if m.encoding != "cdr" {
                return Err(at(format!(
                    "message encoding `{}` is not read (cdr only)",
                    m.encoding
                )));
            }
            each(index, &m.schema, &m.data).map_err(|e| match e {
                Ros2Error::Bag { .. } => e,
                other => at(other.to_string()),
            })?;
        }
        Ok(messages.len())
    }

    /// The messages on `topic`, in file order.
    fn messages_on(&self, topic: &str) -> Result<Vec<RawMessage>, Ros2Error> {
        let mut out = Vec::new();
        for (n, m) in self.stream()?.enumerate() {
            let m = m.map_err(|e| {
                self.error(format!(
                    "message {n} of the file ({} messages of {topic} read): {e}",
                    out.len()
                ))
            })?;
            if m.channel.topic != topic {
                continue;
            }
            out.push(RawMessage {
                log_time_ns: m.log_time,
                encoding: m.channel.message_encoding.clone(),
                schema: schema_name(&m.channel),
                data: m.data.into_owned(),
            });
        }
        Ok(out)
    }

    /// Calls `each` with every frame of `topic` (`sensor_msgs/Image` or
    /// `sensor_msgs/CompressedImage`) in file order, stopping at the first error (its own or
    /// `each`'s). A topic the bag lacks is an error listing the ones it has.
    pub fn for_each_frame(
        &self,
        topic: &str,
        mut each: impl FnMut(BagFrame) -> Result<(), Ros2Error>,
    ) -> Result<usize, Ros2Error> {
        self.for_each_message(topic, |index, schema, data| {
            let (stamp, rgb) = match schema {
                "sensor_msgs/msg/Image" | "sensor_msgs/Image" => {
                    let msg: Image = decode_cdr(data)?;
                    (msg.header.stamp.as_secs_f64(), image_to_rgb(&msg)?)
                }
                "sensor_msgs/msg/CompressedImage" | "sensor_msgs/CompressedImage" => {
                    let msg: CompressedImage = decode_cdr(data)?;
                    (msg.header.stamp.as_secs_f64(), compressed_to_rgb(&msg)?)
                }
                other => {
                    return Err(Ros2Error::Config(format!(
                        "schema `{other}` is not a camera image (sensor_msgs/msg/Image or CompressedImage)"
                    )));
                }
            };
            each(BagFrame {
                index,
                stamp_s: stamp,
                rgb,
            })
        })
    }

    /// Calls `each` with every depth image of `topic` (`sensor_msgs/Image` in `16UC1`
    /// millimetres or `32FC1` metres) as millimetres, 0 where there is no return.
    pub fn for_each_depth(
        &self,
        topic: &str,
        mut each: impl FnMut(DepthFrame) -> Result<(), Ros2Error>,
    ) -> Result<usize, Ros2Error> {
        self.for_each_message(topic, |index, schema, data| {
            if !matches!(schema, "sensor_msgs/msg/Image" | "sensor_msgs/Image") {
                return Err(Ros2Error::Config(format!(
                    "schema `{schema}` is not a depth image (sensor_msgs/msg/Image)"
                )));
            }
            let msg: Image = decode_cdr(data)?;
            each(DepthFrame {
                index,
                stamp_s: msg.header.stamp.as_secs_f64(),
                mm: depth_to_mm(&msg)?,
            })
        })
    }
}

/// The schema name of a channel (`sensor_msgs/msg/Image`), empty without one.
fn schema_name(channel: &mcap::Channel<'_>) -> String {
    channel
        .schema
        .as_ref()
        .map(|s| s.name.clone())
        .unwrap_or_default()
}

/// A message as the bag holds it.
struct RawMessage {
    log_time_ns: u64,
    encoding: String,
    schema: String,
    data: Vec<u8>,
}

/// One depth image of a bag.
#[derive(Debug, Clone)]
pub struct DepthFrame {
    /// Its number on the topic, from 0.
    pub index: usize,
    /// The header's stamp, seconds.
    pub stamp_s: f64,
    /// Depth, millimetres (0: no return).
    pub mm: ImageBuffer<Luma<u16>, Vec<u16>>,
}

/// A depth `sensor_msgs/Image` as millimetres: `16UC1`/`mono16` is millimetres already,
/// `32FC1` metres (rounded; non-finite, negative or beyond 65.535 m become 0). Either byte
/// order, padded rows.
pub fn depth_to_mm(image: &Image) -> Result<ImageBuffer<Luma<u16>, Vec<u16>>, Ros2Error> {
    let bytes_per = match image.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        other => {
            return Err(Ros2Error::Encoding {
                encoding: other.into(),
                supported: "16UC1 (mm), mono16 (mm), 32FC1 (m)".into(),
            });
        }
    };
    let (w, h, step) = (
        image.width as usize,
        image.height as usize,
        image.step as usize,
    );
    let row = w.saturating_mul(bytes_per);
    let need = step.saturating_mul(h.saturating_sub(1)).saturating_add(row);
    if w == 0 || h == 0 || step < row || image.data.len() < need {
        return Err(Ros2Error::BadImage(format!(
            "{w}×{h} {} depth image with step {step} holds {} bytes",
            image.encoding,
            image.data.len()
        )));
    }
    let big = image.is_bigendian != 0;
    let mut mm = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let at = y * step + x * bytes_per;
            let b = &image.data[at..at + bytes_per];
            mm.push(if bytes_per == 2 {
                let v = [b[0], b[1]];
                if big {
                    u16::from_be_bytes(v)
                } else {
                    u16::from_le_bytes(v)
                }
            } else {
                let v = [b[0], b[1], b[2], b[3]];
                let m = if big {
                    f32::from_be_bytes(v)
                } else {
                    f32::from_le_bytes(v)
                };
                let mm = (m as f64 * 1000.0).round();
                if mm.is_finite() && (0.0..=65535.0).contains(&mm) {
                    mm as u16
                } else {
                    0
                }
            });
        }
    }
    ImageBuffer::from_raw(w as u32, h as u32, mm)
        .ok_or_else(|| Ros2Error::BadImage(format!("{w}×{h} depth image")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{Header, Time, encode_cdr};
    use std::borrow::Cow;
    use std::collections::BTreeMap;
    use std::sync::Arc;

    /// A bag with `frames` 2×1 rgb8 images on /cam, written by the `mcap` crate.
    fn bag(frames: u32) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut w = mcap::Writer::new(std::io::Cursor::new(&mut out)).expect("writer");
            let schema = Arc::new(mcap::Schema {
                id: 1,
                name: "sensor_msgs/msg/Image".into(),
                encoding: "ros2msg".into(),
                data: Cow::Borrowed(b""),
            });
            let channel = Arc::new(mcap::Channel {
                id: 1,
                topic: "/cam".into(),
                schema: Some(schema),
                message_encoding: "cdr".into(),
                metadata: BTreeMap::new(),
            });
            for k in 0..frames {
                let image = Image {
                    header: Header {
                        stamp: Time {
                            sec: 10 + k as i32,
                            nanosec: 0,
                        },
                        frame_id: "cam".into(),
                    },
                    height: 1,
                    width: 2,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 6,
                    data: vec![k as u8; 6],
                };
                w.write(&mcap::Message {
                    channel: channel.clone(),
                    sequence: k,
                    log_time: 1_000 + k as u64,
                    publish_time: 1_000 + k as u64,
                    data: Cow::Owned(encode_cdr(&image).expect("encodes")),
                })
                .expect("write");
            }
            w.finish().expect("finish");
        }
        out
    }

    #[test]
    fn frames_come_back_in_order_with_their_stamps() {
        let b = Bag::from_bytes(Path::new("t.mcap"), bag(3)).expect("opens");
        let topics = b.topics().expect("topics");
        assert_eq!(topics.len(), 1);
        assert_eq!((topics[0].name.as_str(), topics[0].messages), ("/cam", 3));
        let mut got = Vec::new();
        let n = b
            .for_each_frame("/cam", |f| {
                got.push((f.index, f.stamp_s, f.rgb.as_raw()[0]));
                Ok(())
            })
            .expect("frames");
        assert_eq!(n, 3);
        assert_eq!(got, vec![(0, 10.0, 0), (1, 11.0, 1), (2, 12.0, 2)]);
        let e = b.for_each_frame("/nope", |_| Ok(())).expect_err("no topic");
        assert!(
            e.to_string().contains("/cam (sensor_msgs/msg/Image)"),
            "{e}"
        );
    }

    #[test]
    fn a_truncated_bag_is_refused_with_where_it_ends() {
        let full = bag(3);
        let cut = full[..full.len() - 40].to_vec();
        let len = cut.len();
        let e = Bag::from_bytes(Path::new("cut.mcap"), cut)
            .err()
            .expect("refused");
        let text = e.to_string();
        assert!(
            text.contains("cut.mcap") && text.contains("truncated"),
            "{text}"
        );
        assert!(text.contains(&format!("byte {len}")), "{text}");
        let e = Bag::from_bytes(Path::new("x.mcap"), b"not a bag".to_vec())
            .err()
            .expect("no magic");
        assert!(e.to_string().contains("not an MCAP file"), "{e}");
    }
}

#[cfg(test)]
mod depth_tests {
    use super::*;

    #[test]
    fn depth_reads_millimetres_and_metres() {
        let mm = Image {
            encoding: "16UC1".into(),
            width: 2,
            height: 1,
            step: 4,
            data: [1500u16.to_le_bytes(), 7u16.to_le_bytes()].concat(),
            ..Image::default()
        };
        assert_eq!(depth_to_mm(&mm).expect("16UC1").as_raw(), &vec![1500, 7]);
        let m = Image {
            encoding: "32FC1".into(),
            width: 3,
            height: 1,
            step: 12,
            is_bigendian: 1,
            data: [
                1.2345f32.to_be_bytes(),
                f32::NAN.to_be_bytes(),
                70.0f32.to_be_bytes(),
            ]
            .concat(),
            ..Image::default()
        };
        assert_eq!(depth_to_mm(&m).expect("32FC1").as_raw(), &vec![1235, 0, 0]);
        let e = depth_to_mm(&Image {
            encoding: "rgb8".into(),
            ..Image::default()
        })
        .expect_err("rgb8");
        assert!(e.to_string().contains("rgb8"), "{e}");
    }
}

#[cfg(test)]
mod malformed_tests {
    use super::*;

    #[test]
    fn malformed_bags_the_fuzzer_found_are_errors_naming_the_file() {
        // Found by the mcap_bag fuzz target: records and chunks whose lengths overrun them,
        // on which the mcap reader adds or subtracts past the integer range (a panic where
        // overflow checks are on) or slices out of bounds (a panic in every build).
        let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../../fuzz/regressions/mcap_bag");
        let mut inputs: Vec<_> = std::fs::read_dir(&dir)
            .expect("regressions")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        inputs.sort();
        assert!(inputs.len() >= 4, "{inputs:?}");
        for path in inputs {
            let bytes = std::fs::read(&path).expect("regression input");
            let read = Bag::from_bytes(Path::new("bad.mcap"), bytes).and_then(|bag| {
                bag.topics()?
                    .iter()
                    .try_for_each(|t| bag.for_each_frame(&t.name, |_| Ok(())).map(|_| ()))
            });
            let e = read.expect_err(&format!("{} is refused", path.display()));
            assert!(e.to_string().starts_with("bad.mcap: "), "{e}");
        }
    }
}
