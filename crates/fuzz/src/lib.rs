//! Fuzz targets: one function per reader of bytes that come from elsewhere. Each takes any
//! bytes, must neither panic, hang nor allocate what the input only claims, and asserts what
//! it can beyond that (a decoded file re-encodes to the same values, sizes agree with the
//! header, two tokenizers with different words cached agree).
//!
//! `cargo +nightly fuzz run <target>` in `fuzz/` drives them with libFuzzer; the tests of
//! this crate replay every kept input (`fuzz/corpus/<target>/`, seeded from the fixtures, and
//! `fuzz/regressions/<target>/`, the inputs that once failed) and run a short deterministic
//! mutation round on each, so CI sees a regression on the next submission.

use std::io::Cursor;
use std::path::Path;
use std::sync::OnceLock;

/// A target: its name (the folder of its corpus) and its function.
pub type Target = (&'static str, fn(&[u8]));

/// Every target.
pub const TARGETS: &[Target] = &[
    ("pickle", pickle),
    ("pth", pth),
    ("safetensors", safetensors),
    ("official_frame", official_frame),
    ("records", records),
    ("rle", rle),
    ("tokenizer", tokenizer),
    ("npy", npy),
    ("png16", png16),
    ("ros2_msg", ros2_msg),
    ("mcap_bag", mcap_bag),
];

/// The pickle reader of `.pth` checkpoints and the official dataset.
pub fn pickle(data: &[u8]) {
    let _ = lelan_model::weights::pickle::parse(data);
}

/// The `.pth` zip reader: container, `data.pkl`, storages and views. A tensor it returns
/// has as many values as its shape says.
pub fn pth(data: &[u8]) {
    if let Ok(tensors) = lelan_model::weights::read_pth_from(Cursor::new(data), Path::new("fuzz")) {
        for t in tensors.values() {
            assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
        }
    }
}

/// The safetensors reader (weights, policy bundles with their config metadata): what it
/// reads, written again as F32 and read back, gives the same values bit for bit and the same
/// metadata.
pub fn safetensors(data: &[u8]) {
    use lelan_model::weights::{read_bytes, to_bytes};
    let path = Path::new("fuzz.safetensors");
    let Ok(file) = read_bytes(data, path) else {
        return;
    };
    for t in file.tensors.values() {
        assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
    }
    let again = read_bytes(&to_bytes(&file.tensors, &file.metadata), path)
        .expect("what was read re-encodes to a readable file");
    assert_eq!(again.metadata, file.metadata);
    assert_eq!(
        again.tensors.keys().collect::<Vec<_>>(),
        file.tensors.keys().collect::<Vec<_>>()
    );
    for (k, t) in &file.tensors {
        let u = &again.tensors[k];
        assert_eq!(u.shape, t.shape, "{k}");
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&u.data), bits(&t.data), "{k}");
    }
    // A bundle's config metadata, when present, is parsed and checked without a panic.
    if let Ok(Some(config)) = lelan_model::weights::native_config(&file, path) {
        let _ = config.validate();
    }
}

/// The official dataset's per-frame pickle decoder.
pub fn official_frame(data: &[u8]) {
    let _ = lelan_data::format::official::decode_frame(data, Path::new("fuzz.pkl"));
}

/// The text files a user or another tool writes: a dataset label line (`labels.jsonl`),
/// `camera.json` (and its projection model, which must not panic on what it accepts),
/// `walk.json` and a `lelan train` run file. The first byte picks which. What parses
/// serialises and parses back equal.
pub fn records(data: &[u8]) {
    use lelan_data::camera::CameraSpec;
    use lelan_data::format::ours::FrameRecord;
    use lelan_data::format::walk::WalkRecord;
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    match kind % 4 {
        0 => {
            if let Ok(r) = serde_json::from_str::<FrameRecord>(text) {
                round_trip(&r);
                camera(&r.camera);
            }
        }
        1 => {
            if let Ok(c) = serde_json::from_str::<CameraSpec>(text) {
                round_trip(&c);
                camera(&c);
            }
        }
        2 => {
            if let Ok(w) = serde_json::from_str::<WalkRecord>(text) {
                round_trip(&w);
                camera(&w.camera);
            }
        }
        _ => {
            let _ = lelan_train::RunFile::parse(text);
        }
    }
}

fn round_trip<T>(value: &T)
where
    T: serde::Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug,
{
    // JSON has no NaN: a value holding one serialises as null and is not expected back.
    let Ok(json) = serde_json::to_string(value) else {
        return;
    };
    if let Ok(back) = serde_json::from_str::<T>(&json)
        && json == serde_json::to_string(&back).expect("serialises again")
    {
        return;
    }
    assert!(
        json.contains("null"),
        "{value:?} serialised as {json} does not parse back to itself"
    );
}

fn camera(spec: &lelan_data::camera::CameraSpec) {
    use nalgebra::{Point2, Point3};
    let Ok(model) = spec.camera_model() else {
        return;
    };
    let (w, h) = model.size();
    for (u, v) in [
        (0.0, 0.0),
        (w as f64 / 2.0, h as f64 / 2.0),
        (w as f64, h as f64),
    ] {
        if let Some(ray) = model.unproject(&Point2::new(u, v)) {
            let _ = model.project(&Point3::from(ray));
        }
    }
    let _ = model.project(&Point3::new(0.3, -0.2, 2.0));
    let _ = spec.depth_kind();
    let _ = spec.level_from_camera(&Point3::new(0.0, 0.0, 1.0));
}

/// COCO's compressed RLE strings and run lists: what decodes encodes to runs that decode to
/// the same, and a mask is built only when the runs cover it exactly (the first four bytes
/// give its claimed size, which may be anything).
pub fn rle(data: &[u8]) {
    use lelan_data::label::segment::{mask_from_rle, rle_counts_from_string, rle_counts_to_string};
    let (size, text) = data.split_at(data.len().min(4));
    let Ok(text) = std::str::from_utf8(text) else {
        return;
    };
    let Ok(counts) = rle_counts_from_string(text) else {
        return;
    };
    let encoded = rle_counts_to_string(&counts);
    assert_eq!(
        rle_counts_from_string(&encoded).as_deref(),
        Ok(&counts[..]),
        "{text:?} → {counts:?} → {encoded:?}"
    );
    let mut dims = [0u8; 4];
    dims[..size.len()].copy_from_slice(size);
    let height = u16::from_le_bytes([dims[0], dims[1]]) as usize;
    let width = u16::from_le_bytes([dims[2], dims[3]]) as usize;
    if let Ok(mask) = mask_from_rle(&counts, height, width) {
        let ones: u64 = counts.iter().skip(1).step_by(2).map(|&c| c as u64).sum();
        assert_eq!(mask.area() as u64, ones);
    }
}

fn clip_tokenizer() -> &'static lelan_model::text::ClipTokenizer {
    static TOKENIZER: OnceLock<lelan_model::text::ClipTokenizer> = OnceLock::new();
    TOKENIZER.get_or_init(lelan_model::text::ClipTokenizer::openai)
}

/// The CLIP text cleaner and tokenizer on any text (invalid UTF-8 replaced, as a prompt
/// taken from bytes is): ids within the vocabulary, `[SOT, …, EOT]` within the context, and
/// the same ids from two tokenizers whose word caches hold different words.
pub fn tokenizer(data: &[u8]) {
    use lelan_model::text::{CONTEXT_LENGTH, ClipTokenizer, EOT, SOT, clean};
    let text = String::from_utf8_lossy(data);
    let cleaned = clean(&text);
    let warm = clip_tokenizer();
    let tokens = warm.tokenize(&cleaned);
    assert!(tokens.ids.len() <= CONTEXT_LENGTH && tokens.ids.len() >= 2);
    assert_eq!(
        (tokens.ids[0], *tokens.ids.last().expect("EOT")),
        (SOT, EOT)
    );
    let vocab = warm.vocab_size() as u32;
    assert!(tokens.ids.iter().all(|&id| id < vocab));
    // A second tokenizer, asked for one input in sixteen: its cache holds other words than
    // the first one's, so the two agree only if the cache never changes a result.
    static SECOND: OnceLock<ClipTokenizer> = OnceLock::new();
    if data.len() % 16 == 1 {
        let second = SECOND.get_or_init(ClipTokenizer::openai);
        assert_eq!(second.encode(&cleaned), warm.encode(&cleaned));
    }
}

/// The `.npy` depth reader: as many values as the header's shape, and a float32 array read
/// back from what `write_npy_f32` writes of it.
pub fn npy(data: &[u8]) {
    use lelan_data::label::depth::{read_npy, write_npy_f32};
    let Ok((w, h, values)) = read_npy(data) else {
        return;
    };
    assert_eq!(values.len(), w * h);
    let back = read_npy(&write_npy_f32(w, h, &values)).expect("written .npy reads");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!((back.0, back.1), (w, h));
    assert_eq!(bits(&back.2), bits(&values));
}

/// The 16-bit PNG reader (instance masks, depth in millimetres): as many values as pixels.
pub fn png16(data: &[u8]) {
    if let Ok((w, h, values)) =
        lelan_data::label::segment::decode_png16(data, Path::new("fuzz.png"))
    {
        assert_eq!(values.len(), w * h);
    }
}

/// The ROS 2 message decoders (CDR behind its encapsulation header, as bags store messages):
/// the first byte after the header picks the type, the rest is decoded as it. A message that
/// decodes re-encodes (little-endian) to bytes that decode to the same message; an `Image`
/// that converts to RGB has the size its header says.
pub fn ros2_msg(data: &[u8]) {
    use lelan_ros2::msg::{
        CompressedImage, Image, LaserScan, Odometry, Path as RosPath, RosMessage, StringMsg, Twist,
        decode_cdr, encode_cdr,
    };
    fn round_trip<T: RosMessage + PartialEq>(bytes: &[u8]) -> Option<T> {
        let m: T = decode_cdr(bytes).ok()?;
        let again: T = decode_cdr(&encode_cdr(&m).expect("a decoded message encodes"))
            .expect("what was encoded decodes");
        // NaN fields compare unequal to themselves; compare the encodings instead.
        assert_eq!(
            encode_cdr(&again).expect("encodes"),
            encode_cdr(&m).expect("encodes")
        );
        Some(m)
    }
    let Some((&pick, rest)) = data.split_first() else {
        return;
    };
    let mut bytes = vec![0u8, 1, 0, 0];
    bytes.extend_from_slice(rest);
    // Half the inputs keep their own encapsulation header (big-endian, unknown kinds).
    let bytes = if pick & 0x80 != 0 { rest } else { &bytes[..] };
    match pick % 7 {
        0 => {
            if let Some(m) = round_trip::<Image>(bytes)
                && let Ok(rgb) = lelan_ros2::convert::image_to_rgb(&m)
            {
                assert_eq!((rgb.width(), rgb.height()), (m.width, m.height));
            }
            if let Ok(m) = decode_cdr::<Image>(bytes)
                && let Ok(mm) = lelan_ros2::bag::depth_to_mm(&m)
            {
                assert_eq!(mm.dimensions(), (m.width, m.height));
            }
        }
        1 => {
            if let Some(m) = round_trip::<CompressedImage>(bytes) {
                let _ = lelan_ros2::convert::compressed_to_rgb(&m);
            }
        }
        2 => {
            round_trip::<Twist>(bytes);
        }
        3 => {
            if let Some(m) = round_trip::<LaserScan>(bytes) {
                for p in lelan_ros2::convert::scan_points(&m, (0.0, 0.0)) {
                    assert!(p[0].is_finite() && p[1].is_finite());
                }
            }
        }
        4 => {
            round_trip::<Odometry>(bytes);
        }
        5 => {
            round_trip::<RosPath>(bytes);
        }
        _ => {
            round_trip::<StringMsg>(bytes);
        }
    }
}

/// The rosbag2 MCAP reader: opening, listing topics, and decoding every topic's messages as
/// camera frames and as depth. A frame it gives has pixels.
pub fn mcap_bag(data: &[u8]) {
    let Ok(bag) = lelan_ros2::bag::Bag::from_bytes(Path::new("fuzz.mcap"), data.to_vec()) else {
        return;
    };
    let Ok(topics) = bag.topics() else {
        return;
    };
    for t in topics {
        let _ = bag.for_each_frame(&t.name, |f| {
            assert!(f.rgb.width() > 0 && f.rgb.height() > 0);
            Ok(())
        });
        let _ = bag.for_each_depth(&t.name, |_| Ok(()));
    }
}
