//! The labeling pipeline and our dataset format: chat stages against a local server,
//! resumable and sharded writing, checksums, label quality against simulator ground truth.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::path::Path;

use base64::Engine;
use image::RgbImage;
use lelan_data::batch::SampleRng;
use lelan_data::camera::CameraSpec;
use lelan_data::format::ours::{ImageFormat, Shard, ShardWriter, read_dataset};
use lelan_data::format::walk::Walk;
use lelan_data::label::chat::ChatEndpoint;
use lelan_data::label::degrade::{Degradation, NoisyDepth};
use lelan_data::label::depth::{DepthFiles, DepthFormat};
use lelan_data::label::describe::{AttributeDescriber, ChatDescriber, Describer};
use lelan_data::label::instruct::{ChatInstructor, Instructor, TEMPLATES, TemplateInstructor};
use lelan_data::label::quality::Quality;
use lelan_data::label::segment::{
    CocoRleFiles, InstanceMasks, Mask, Segment, Segmenter, read_png16, rle_counts_to_string,
};
use lelan_data::label::{FrameInput, LabelConfig, LabelError, Sources, Stages, label_frame};
use lelan_sim::walk::{Carrier, film, write_walk};
use lelan_sim::world::{SceneKind, Split, World};
use lelan_tests::scratch_dir;

/// A one-thread HTTP server answering each request with the next canned `(status, body)`;
/// the requests it saw (headers + body) come back through the join handle.
fn serve(replies: Vec<(u16, String)>) -> (String, std::thread::JoinHandle<Vec<String>>) {
    let listener = TcpListener::bind("127.0.0.1:0").expect("bind");
    let url = format!("http://{}/v1", listener.local_addr().expect("addr"));
    let handle = std::thread::spawn(move || {
        let mut seen = Vec::new();
        for (status, body) in replies {
            let (mut stream, _) = listener.accept().expect("accept");
            let mut reader = BufReader::new(stream.try_clone().expect("clone"));
            let (mut head, mut length) = (String::new(), 0usize);
            loop {
                let mut line = String::new();
                reader.read_line(&mut line).expect("header");
                if line.to_lowercase().starts_with("content-length:") {
                    length = line[15..].trim().parse().expect("length");
                }
                if line == "\r\n" || line.is_empty() {
                    break;
                }
                head += &line;
            }
            let mut request = vec![0u8; length];
            reader.read_exact(&mut request).expect("body");
            seen.push(format!("{head}\n{}", String::from_utf8_lossy(&request)));
            let reply = format!(
                "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            stream.write_all(reply.as_bytes()).expect("reply");
        }
        seen
    });
    (url, handle)
}

fn chat_reply(text: &str) -> String {
    serde_json::json!({ "choices": [ { "message": { "role": "assistant", "content": text } } ] })
        .to_string()
}

fn endpoint(url: &str) -> ChatEndpoint {
    ChatEndpoint {
        base_url: url.to_string(),
        model: "test-model".into(),
        api_key: Some("sk-test".into()),
        timeout_s: 10,
    }
}

fn camera(w: usize, h: usize) -> CameraSpec {
    CameraSpec::pinhole(
        &lelan_data::camera::Pinhole::from_hfov(w, h, 90.0),
        0.5,
        0.0,
    )
}

#[test]
fn chat_stages_talk_to_an_openai_compatible_server() {
    let (url, server) = serve(vec![
        (200, chat_reply("A white and grey chair.")),
        (
            200,
            chat_reply("1. Go to the white and grey chair\n2. head over to the grey seat\n"),
        ),
        (500, "{\"error\": \"overloaded\"}".into()),
        (200, "{\"choices\": []}".into()),
    ]);
    let crop = RgbImage::from_pixel(12, 9, image::Rgb([200, 10, 10]));
    let cam = camera(12, 9);
    let frame = FrameInput {
        sequence: "s",
        index: 0,
        stem: "0",
        image: &crop,
        camera: &cam,
    };
    let segment = Segment {
        mask: Mask {
            width: 12,
            height: 9,
            bits: vec![true; 108],
        },
        score: 1.0,
        instance: None,
    };
    let mut vlm = ChatDescriber {
        endpoint: endpoint(&url),
    };
    assert_eq!(
        vlm.describe(&crop, &segment, &frame)
            .expect("described")
            .as_deref(),
        Some("white and grey chair")
    );
    let mut llm = ChatInstructor {
        endpoint: endpoint(&url),
        count: 5,
    };
    assert_eq!(
        llm.instruct("white and grey chair").expect("prompts"),
        [
            "Go to the white and grey chair",
            "head over to the grey seat"
        ]
    );
    // A server error and a reply without choices name the endpoint.
    let err = llm.instruct("chair").expect_err("500");
    assert!(
        matches!(&err, LabelError::Http { endpoint, .. } if endpoint.ends_with("/v1/chat/completions")),
        "{err}"
    );
    let err = llm.instruct("chair").expect_err("no choices");
    assert!(
        err.to_string().contains("choices[0].message.content"),
        "{err}"
    );
    let seen = server.join().expect("server");
    // The describe request carried the model, the key and the crop as a PNG data URL.
    let first = &seen[0];
    assert!(first.starts_with("POST /v1/chat/completions"), "{first}");
    assert!(
        first
            .to_lowercase()
            .contains("authorization: bearer sk-test")
    );
    let body: serde_json::Value =
        serde_json::from_str(first.split_once("\n\n").expect("body").1.trim()).expect("json");
    assert_eq!(body["model"], "test-model");
    let url = body["messages"][0]["content"][1]["image_url"]["url"]
        .as_str()
        .expect("image url");
    let png = base64::engine::general_purpose::STANDARD
        .decode(
            url.strip_prefix("data:image/png;base64,")
                .expect("data url"),
        )
        .expect("base64");
    let decoded = image::load_from_memory(&png).expect("png").to_rgb8();
    assert_eq!(decoded, crop);
    assert!(seen[1].contains("white and grey chair"));
}

#[test]
fn offline_templates_stay_out_of_the_evaluation_prompts() {
    let (go, long, implicit) = lelan_sim::prompt::templates(Split::Eval);
    for t in TEMPLATES {
        assert!(
            !go.contains(&t) && !long.contains(&t) && !implicit.contains(&t),
            "{t} is an evaluation template"
        );
    }
    // And no prompt they make starts the way an evaluation prompt does.
    let made = TemplateInstructor.instruct("red chair").expect("prompts");
    for p in &made {
        for t in go.iter().chain(long) {
            let head = t.split("{}").next().unwrap_or_default();
            assert!(
                !p.starts_with(head),
                "{p:?} starts like the evaluation template {t:?}"
            );
        }
    }
}

/// Films a small walk into `dir`.
fn walk(dir: &Path, seed: u64, fisheye: bool, frames: usize) -> Walk {
    let world = World::generate(seed, Split::Train, SceneKind::ALL[seed as usize % 4]);
    let mut rng = SampleRng(seed);
    let rig = Carrier::Robot.random_rig_with(&mut rng, 128, 128, Some(fisheye));
    let shot = film(&world, &rig, Carrier::Robot, frames, 0.5, &mut rng);
    write_walk(dir, &world, &rig, Carrier::Robot, 0.5, &shot).expect("walk written");
    Walk::open(dir).expect("walk opens")
}

fn walk_stages(w: &Walk, depth: Degradation) -> Stages {
    let truth = w.truth().expect("truth").expect("truth present");
    Stages {
        segment: Box::new(InstanceMasks {
            dir: w.root.join("truth/instance"),
            min_pixels: 1,
        }),
        describe: Box::new(AttributeDescriber::new(&truth.objects)),
        instruct: Box::new(TemplateInstructor),
        depth: Box::new(NoisyDepth::new(
            DepthFiles {
                dir: w.root.join("truth/depth"),
                format: DepthFormat::PngMillimetres,
                kind: w.record.camera.depth_kind().expect("kind"),
            },
            depth,
        )),
    }
}

fn label_walk(w: &Walk, depth: Degradation) -> (Quality, Vec<Vec<[f64; 3]>>) {
    let truth = w.truth().expect("truth").expect("truth present");
    let mut stages = walk_stages(w, depth);
    let config = LabelConfig::default();
    let mut quality = Quality::default();
    let mut poses = Vec::new();
    for (i, path) in w.frames.iter().enumerate() {
        let image = image::open(path).expect("frame").to_rgb8();
        let stem = format!("{i:06}");
        let frame = FrameInput {
            sequence: "w",
            index: i,
            stem: &stem,
            image: &image,
            camera: &w.record.camera,
        };
        let labels = label_frame(&frame, &mut stages, &config).expect("labels");
        let depth: Vec<f32> = read_png16(&w.truth_depth(i))
            .expect("depth")
            .2
            .into_iter()
            .map(|v| v as f32 / 1000.0)
            .collect();
        let instance = read_png16(&w.truth_instance(i)).expect("mask").2;
        quality.add(
            &labels,
            &truth.poses[i],
            &truth.objects,
            &w.record.camera,
            &depth,
            &instance,
            config.min_pixels,
        );
        poses.push(labels.objects.iter().map(|o| o.pose_median).collect());
    }
    (quality, poses)
}

#[test]
fn labels_from_true_inputs_are_the_ideal_labels_for_pinhole_and_fisheye() {
    for (k, fisheye) in [false, true].into_iter().enumerate() {
        let dir = scratch_dir(&format!("label_walk_{k}"));
        let w = walk(&dir, 20 + k as u64, fisheye, 12);
        let (q, poses) = label_walk(&w, Degradation::default());
        assert!(
            q.matched > 10,
            "fisheye {fisheye}: only {} objects matched",
            q.matched
        );
        // True masks and true depth (mm-quantised, the same file the ideal reads): the label is
        // the ideal label.
        assert!(
            q.median_error_to_ideal_m().expect("errors") < 1e-9,
            "{}",
            q.summary()
        );
        assert!(q.error_to_ideal_m.iter().all(|e| *e < 1e-9));
        assert!(q.kept_fraction() > 0.8, "{}", q.summary());
        assert_eq!(q.valid_prompts, q.prompts);
        // The visible surface's median lies within an object's reach of its footprint centre.
        assert!(
            q.median_error_to_centre_m().expect("errors") < 0.5,
            "{}",
            q.summary()
        );
        // A depth scale error of 1.1 scales every point, so every label by exactly 1.1 (the
        // median commutes with a positive scale); errors to the ideal are 0.1 × its distance.
        let (_, scaled) = label_walk(
            &w,
            Degradation {
                depth_scale: 1.1,
                ..Default::default()
            },
        );
        let mut checked = 0;
        for (a, b) in poses.iter().zip(&scaled) {
            // Objects near the 10 m cut or the pixel floor may differ; compare frames that kept
            // the same objects.
            if a.len() != b.len() {
                continue;
            }
            for (p, q) in a.iter().zip(b) {
                for axis in 0..3 {
                    assert!(
                        (q[axis] - 1.1 * p[axis]).abs() < 1e-3 * p[axis].abs().max(1.0),
                        "{q:?} vs 1.1 × {p:?}"
                    );
                }
                checked += 1;
            }
        }
        assert!(checked > 10);
    }
}

fn record_sources() -> Sources {
    Sources {
        segment: "s".into(),
        describe: "d".into(),
        instruct: "i".into(),
        depth: "z".into(),
        teacher: "t".into(),
    }
}

#[test]
fn a_killed_labeling_run_resumes_without_writing_anything_twice() {
    let cam = camera(16, 12);
    let images: Vec<RgbImage> = (0..6u8)
        .map(|k| RgbImage::from_pixel(16, 12, image::Rgb([k * 40, 100, 200 - k * 30])))
        .collect();
    let label = |k: usize| lelan_data::label::ObjectLabel {
        bbox: [1, 5, 2, 9],
        pose_median: [0.1 * k as f64, 0.4, 2.0],
        description: format!("object {k}"),
        prompts: vec![format!("go to the object {k}")],
        teacher: Some(vec![[1.0, 0.0]; 8]),
        obstacles_m: Vec::new(),
        area_px: 30,
        score: 0.9,
        instance: None,
    };
    // Uninterrupted.
    let whole = scratch_dir("resume_whole");
    let mut w = ShardWriter::open(&whole, Shard::ALL, ImageFormat::Png).expect("open");
    for (k, img) in images.iter().enumerate() {
        assert!(
            w.append(img, "seq", k, &cam, vec![label(k)], record_sources())
                .expect("append")
        );
    }
    drop(w);
    // Killed after 3 frames, in the middle of writing the 4th line, with a stray temp image.
    let killed = scratch_dir("resume_killed");
    let mut w = ShardWriter::open(&killed, Shard::ALL, ImageFormat::Png).expect("open");
    for (k, img) in images.iter().enumerate().take(3) {
        w.append(img, "seq", k, &cam, vec![label(k)], record_sources())
            .expect("append");
    }
    drop(w);
    let shard = killed.join(Shard::ALL.folder());
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(shard.join("labels.jsonl"))
        .expect("labels");
    let partial = b"{\"version\":1,\"sequence\":\"seq\",\"ind";
    f.write_all(partial).expect("partial line");
    std::fs::write(shard.join("frames/seq/00000003.png.tmp"), b"half an image").expect("tmp");
    let mut w = ShardWriter::open(&killed, Shard::ALL, ImageFormat::Png).expect("reopen");
    assert_eq!(w.truncated_bytes, partial.len() as u64);
    assert_eq!(w.len(), 3);
    for (k, img) in images.iter().enumerate() {
        let wrote = w
            .append(img, "seq", k, &cam, vec![label(k)], record_sources())
            .expect("append");
        assert_eq!(wrote, k >= 3, "frame {k}");
    }
    drop(w);
    let read = |root: &Path| {
        std::fs::read(root.join(Shard::ALL.folder()).join("labels.jsonl")).expect("labels")
    };
    assert_eq!(
        read(&whole),
        read(&killed),
        "resumed labels differ from an uninterrupted run"
    );
    let report = read_dataset(&killed, true, true).expect("dataset");
    assert_eq!(report.frames.len(), 6);
    assert_eq!(
        report.frames[4].objects[0].teacher.as_deref(),
        Some(&[[1.0, 0.0]; 8][..])
    );
    // A flipped byte in an image is caught by its checksum.
    let img = killed
        .join(Shard::ALL.folder())
        .join(&report.records[2].image);
    let mut bytes = std::fs::read(&img).expect("image");
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&img, bytes).expect("corrupt");
    let lenient = read_dataset(&killed, true, false).expect("lenient read");
    assert_eq!((lenient.frames.len(), lenient.bad_images.len()), (5, 1));
    assert!(read_dataset(&killed, true, true).is_err());
}

#[test]
fn shards_split_a_corpus_into_disjoint_parts_of_one_dataset() {
    assert_eq!(Shard::parse("2/5"), Ok(Shard { index: 2, count: 5 }));
    for bad in ["5/5", "1", "a/2", "0/0"] {
        assert!(Shard::parse(bad).is_err(), "{bad}");
    }
    let cam = camera(8, 8);
    let root = scratch_dir("shards");
    let n = 3;
    for i in 0..n {
        let shard = Shard { index: i, count: n };
        let mut w = ShardWriter::open(&root, shard, ImageFormat::Jpeg).expect("open");
        for k in (0..10).filter(|k| shard.contains(*k)) {
            let img = RgbImage::from_pixel(8, 8, image::Rgb([k as u8 * 20, 0, 0]));
            w.append(&img, "s", k, &cam, Vec::new(), record_sources())
                .expect("append");
        }
    }
    let report = read_dataset(&root, true, true).expect("read");
    let mut got: Vec<usize> = report.frames.iter().map(|f| f.index).collect();
    got.sort();
    assert_eq!(got, (0..10).collect::<Vec<_>>());
}

#[test]
fn coco_rle_files_become_masks() {
    let dir = scratch_dir("coco_rle");
    // A 4×3 frame (h = 3, w = 4) with column 1 fully set: column-major runs [3, 3, 6].
    let json = format!(
        "[{{\"segmentation\": {{\"size\": [3, 4], \"counts\": \"{}\"}}, \"score\": 0.8}}, {{\"segmentation\": {{\"size\": [3, 4], \"counts\": [0, 1, 11]}}}}]",
        rle_counts_to_string(&[3, 3, 6])
    );
    std::fs::write(dir.join("f.json"), json).expect("write");
    let image = RgbImage::new(4, 3);
    let cam = camera(4, 3);
    let frame = FrameInput {
        sequence: "",
        index: 0,
        stem: "f",
        image: &image,
        camera: &cam,
    };
    let mut seg = CocoRleFiles {
        dir: dir.to_path_buf(),
    };
    let s = seg.segment(&frame).expect("segments");
    assert_eq!(s.len(), 2);
    assert_eq!(s[0].score, 0.8);
    assert_eq!(s[0].mask.bbox(), Some([0, 3, 1, 2]));
    assert_eq!(s[1].score, 1.0);
    assert_eq!(s[1].mask.bits.iter().position(|&b| b), Some(0));
    // A mask of the wrong size names the file and the sizes.
    std::fs::write(
        dir.join("g.json"),
        "[{\"segmentation\": {\"size\": [5, 5], \"counts\": [25]}}]",
    )
    .expect("write");
    let frame = FrameInput { stem: "g", ..frame };
    let err = seg.segment(&frame).expect_err("size");
    assert!(
        err.to_string().contains("g.json") && err.to_string().contains("5×5"),
        "{err}"
    );
}

#[test]
fn a_label_job_over_a_walk_labels_as_the_stages_do_and_resumes_with_nothing_twice() {
    use lelan_data::label::job::{
        JobError, LabelInput, LabelJob, StageChoice, build_stages, walk_items,
    };
    let dir = scratch_dir("label_job");
    let w = walk(&dir.join("w7"), 7, false, 6);
    // The frames by hand, with the walk's own stages: what the job must write.
    let (_, by_hand) = label_walk(&w, Degradation::default());
    let inputs = vec![LabelInput {
        camera: w.record.camera.clone(),
        walk: Some(w.clone()),
    }];
    let mut items = walk_items(&w, 0);
    assert_eq!(items.len(), 6);
    assert_eq!(
        (
            items[4].sequence.as_str(),
            items[4].index,
            items[4].stem.as_str()
        ),
        ("w7", 4, "000004")
    );
    let config = LabelConfig::default();
    let stages = || vec![build_stages(&StageChoice::default(), &inputs[0]).expect("walk stages")];
    let out = dir.join("out");
    // A corrupt frame 2: skipped and named, the others written.
    let bad = dir.join("bad.png");
    std::fs::write(&bad, b"not a png").expect("bad frame");
    let good = items[2].image.clone();
    items[2].image = bad.clone();
    let job = LabelJob {
        inputs: &inputs,
        items: &items,
        config: &config,
        teachers: None,
        strict: false,
        quality: true,
    };
    let mut writer = ShardWriter::open(&out, Shard::ALL, ImageFormat::Png).expect("open");
    let mut positions = Vec::new();
    let report = job
        .run(&mut stages(), &mut writer, Shard::ALL, |p| {
            positions.push(p.position)
        })
        .expect("labels");
    assert_eq!(report.labeled, 5);
    assert_eq!(positions, [1, 2, 4, 5, 6]);
    assert_eq!(report.skipped.len(), 1);
    assert!(
        report.skipped[0].contains("bad.png"),
        "{:?}",
        report.skipped
    );
    assert_eq!(report.quality.frames, 5);
    let kept: usize = by_hand
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != 2)
        .map(|(_, p)| p.len())
        .sum();
    assert_eq!(report.objects, kept);
    // Under strict the same frame stops the run, naming it.
    let strict = LabelJob {
        strict: true,
        ..job
    };
    let mut other =
        ShardWriter::open(&dir.join("strict"), Shard::ALL, ImageFormat::Png).expect("open");
    match strict.run(&mut stages(), &mut other, Shard::ALL, |_| {}) {
        Err(JobError::Image { path, .. }) => assert_eq!(path, bad),
        other => panic!("expected the bad frame's error, got {other:?}"),
    }
    // The frame mended, a second run writes it alone; a third writes nothing.
    items[2].image = good;
    let job = LabelJob {
        inputs: &inputs,
        items: &items,
        config: &config,
        teachers: None,
        strict: false,
        quality: false,
    };
    drop(writer);
    let mut writer = ShardWriter::open(&out, Shard::ALL, ImageFormat::Png).expect("reopen");
    let again = job
        .run(&mut stages(), &mut writer, Shard::ALL, |_| {})
        .expect("labels");
    assert_eq!((again.labeled, again.objects), (1, by_hand[2].len()));
    let none = job
        .run(&mut stages(), &mut writer, Shard::ALL, |_| {})
        .expect("labels");
    assert_eq!(none.labeled, 0);
    drop(writer);
    // What was written is what the stages give, frame by frame.
    let report = read_dataset(&out, true, true).expect("dataset");
    let mut records = report.records.clone();
    records.sort_by_key(|r| r.index);
    assert_eq!(records.len(), 6);
    for (r, poses) in records.iter().zip(&by_hand) {
        let written: Vec<[f64; 3]> = r.objects.iter().map(|o| o.pose_median).collect();
        assert_eq!(&written, poses, "frame {}", r.index);
    }
}
