//! `lelan label --bag`: a recording's camera and depth topics become the same labels as the
//! folder of frames and depth they were recorded from. A simulator walk supplies the frames,
//! its true depth (16-bit millimetres) and its instance masks (as COCO run lengths, what a
//! segmenter would write); a bag holds the frames (rgb8) and the depth (32FC1 metres, a
//! depth camera's usual encoding) with stamps 0.1 s apart.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use lelan_data::format::ours::read_dataset;
use lelan_data::format::walk::Walk;
use lelan_ros2::msg::{Header, Image, Time, encode_cdr};

/// A describe stage for frames without truth: an OpenAI-compatible endpoint that calls every
/// object a "red chair" (both labelings ask it the same questions).
fn vlm() -> String {
    use std::io::{BufRead, BufReader, Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let url = format!("http://{}/v1", listener.local_addr().expect("addr"));
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let mut reader = BufReader::new(stream.try_clone().expect("clone"));
            let mut length = 0usize;
            loop {
                let mut line = String::new();
                if reader.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
                    break;
                }
                if let Some(v) = line.to_lowercase().strip_prefix("content-length:") {
                    length = v.trim().parse().unwrap_or(0);
                }
            }
            let mut body = vec![0u8; length];
            let _ = reader.read_exact(&mut body);
            let reply =
                r#"{"choices": [{"message": {"role": "assistant", "content": "red chair"}}]}"#;
            let _ = write!(
                stream,
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    url
}

fn lelan(args: &[&str], vlm: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_lelan"))
        .args(args)
        .env("LELAN_VLM_ENDPOINT", vlm)
        .env("LELAN_VLM_MODEL", "test")
        .output()
        .expect("lelan runs");
    assert!(
        out.status.success(),
        "lelan {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Column-major (COCO) run lengths of the pixels equal to `id`, starting with a 0-run.
fn runs(mask: &image::ImageBuffer<image::Luma<u16>, Vec<u16>>, id: u16) -> Vec<u32> {
    let (w, h) = mask.dimensions();
    let mut out = Vec::new();
    let (mut value, mut run) = (false, 0u32);
    for x in 0..w {
        for y in 0..h {
            let v = mask.get_pixel(x, y).0[0] == id;
            if v != value {
                out.push(run);
                (value, run) = (v, 0);
            }
            run += 1;
        }
    }
    out.push(run);
    out
}

fn channel(id: u16, topic: &str) -> Arc<mcap::Channel<'static>> {
    Arc::new(mcap::Channel {
        id,
        topic: topic.into(),
        schema: Some(Arc::new(mcap::Schema {
            id,
            name: "sensor_msgs/msg/Image".into(),
            encoding: "ros2msg".into(),
            data: Cow::Borrowed(b""),
        })),
        message_encoding: "cdr".into(),
        metadata: BTreeMap::new(),
    })
}

#[test]
fn a_bag_labels_as_the_folder_it_was_recorded_from() {
    let dir = std::env::temp_dir().join(format!("lelan_label_bag_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let walk_dir = dir.join("walk");
    lelan(
        &[
            "sim",
            "walk",
            "--seed",
            "5",
            "--carrier",
            "robot",
            "--lens",
            "pinhole",
            "--frames",
            "6",
            "--size",
            "96",
            "--clutter",
            "3",
            "--out",
            s(&walk_dir),
        ],
        "",
    );
    let vlm = vlm();
    let walk = Walk::open(&walk_dir).expect("walk");
    let camera = dir.join("camera.json");
    std::fs::write(
        &camera,
        serde_json::to_string(&walk.record.camera).expect("camera json"),
    )
    .expect("camera.json");
    let segments = dir.join("segments");
    std::fs::create_dir_all(&segments).expect("segments");
    let bag = dir.join("run.mcap");
    let mut file = std::io::BufWriter::new(std::fs::File::create(&bag).expect("bag"));
    let mut w = mcap::Writer::new(&mut file).expect("mcap writer");
    let (cam, depth) = (channel(1, "/camera/image_raw"), channel(2, "/camera/depth"));
    let frames: Vec<PathBuf> = {
        let mut v: Vec<PathBuf> = std::fs::read_dir(walk_dir.join("frames"))
            .expect("frames")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        v.sort();
        v
    };
    assert_eq!(frames.len(), 6);
    for (i, frame) in frames.iter().enumerate() {
        let rgb = image::open(frame).expect("frame").to_rgb8();
        let t = Time::from_secs_f64(10.0 + 0.1 * i as f64);
        let header = Header {
            stamp: t,
            frame_id: "camera".into(),
        };
        let msg = lelan_ros2::convert::rgb_to_image(&rgb, header.clone());
        let log_time = 10_000_000_000 + i as u64 * 100_000_000;
        let write = |w: &mut mcap::Writer<_>, ch: &Arc<mcap::Channel<'static>>, data: Vec<u8>| {
            w.write(&mcap::Message {
                channel: ch.clone(),
                sequence: i as u32,
                log_time,
                publish_time: log_time,
                data: Cow::Owned(data),
            })
            .expect("write");
        };
        write(&mut w, &cam, encode_cdr(&msg).expect("cdr"));
        // Depth in metres as a depth camera sends it: millimetres / 1000 in f32, which the
        // reader rounds back to the same millimetres.
        let mm = image::open(walk.truth_depth(i)).expect("depth").to_luma16();
        let (dw, dh) = mm.dimensions();
        let data: Vec<u8> = mm
            .pixels()
            .flat_map(|p| (p.0[0] as f32 / 1000.0).to_le_bytes())
            .collect();
        let depth_msg = Image {
            header,
            height: dh,
            width: dw,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: dw * 4,
            data,
        };
        write(&mut w, &depth, encode_cdr(&depth_msg).expect("cdr"));
        // Segments: every instance of the frame's mask.
        let instance = image::open(walk.truth_instance(i))
            .expect("mask")
            .to_luma16();
        let mut ids: Vec<u16> = instance
            .pixels()
            .map(|p| p.0[0])
            .filter(|v| *v != 0)
            .collect();
        ids.sort();
        ids.dedup();
        let (iw, ih) = instance.dimensions();
        let results: Vec<serde_json::Value> = ids
            .iter()
            .map(|id| {
                serde_json::json!({"segmentation": {"size": [ih, iw], "counts": runs(&instance, *id)}})
            })
            .collect();
        std::fs::write(
            segments.join(format!("{i:06}.json")),
            serde_json::to_string(&results).expect("json"),
        )
        .expect("segments");
    }
    w.finish().expect("finish");
    drop(w);
    drop(file);

    let from_folder = dir.join("from_folder");
    lelan(
        &[
            "label",
            "--frames",
            s(&walk_dir.join("frames")),
            "--camera",
            s(&camera),
            "--segments",
            s(&segments),
            "--depth",
            s(&walk_dir.join("truth/depth")),
            "--image-format",
            "png",
            "--out",
            s(&from_folder),
        ],
        &vlm,
    );
    let from_bag = dir.join("from_bag");
    lelan(
        &[
            "label",
            "--bag",
            s(&bag),
            "--depth-topic",
            "/camera/depth",
            "--camera",
            s(&camera),
            "--segments",
            s(&segments),
            "--image-format",
            "png",
            "--out",
            s(&from_bag),
        ],
        &vlm,
    );
    let a = read_dataset(&from_folder, true, true).expect("folder dataset");
    let b = read_dataset(&from_bag, true, true).expect("bag dataset");
    assert_eq!(a.records.len(), 6);
    assert_eq!(b.records.len(), a.records.len());
    let objects: usize = a.records.iter().map(|r| r.objects.len()).sum();
    assert!(objects > 0, "the walk's frames hold labeled objects");
    for (x, y) in a.records.iter().zip(&b.records) {
        assert_eq!(x.index, y.index);
        assert_eq!(x.sha256, y.sha256, "frame {}: the same pixels", x.index);
        assert_eq!(
            serde_json::to_value(&x.objects).expect("json"),
            serde_json::to_value(&y.objects).expect("json"),
            "frame {}: the same labels",
            x.index
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
