//! `lelan label`: label simulator walks or folders of frames into our dataset format, and
//! `lelan data stats`: what a dataset holds.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use lelan_data::camera::CameraSpec;
use lelan_data::format::ours::{ImageFormat, Shard, ShardWriter, read_dataset};
use lelan_data::format::walk::Walk;
use lelan_data::label::LabelConfig;
use lelan_data::label::degrade::Degradation;
use lelan_data::label::depth::DepthFormat;
use lelan_data::label::instruct::noun_of;
use lelan_data::label::job::{
    DescribeChoice, InstructChoice, LabelInput, LabelJob, StageChoice, build_stages, folder_items,
    label_walks_quality, walk_items,
};

/// Which implementation each stage uses, and the degradations (walk defaults: the walk's own
/// masks, depth and attributes, the offline templates, nothing degraded).
#[derive(clap::Args, Debug, Clone)]
pub struct StageArgs {
    /// Segments a segmenter wrote: <stem>.json in COCO RLE result format.
    #[arg(long)]
    pub segments: Option<PathBuf>,
    /// Depth a depth estimator wrote: <stem>.png (16-bit mm) or <stem>.npy (metres).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Format of --depth: png-mm or npy.
    #[arg(long, default_value = "png-mm")]
    pub depth_format: String,
    /// Describe stage: attributes (walks) or vlm (LELAN_VLM_ENDPOINT / _MODEL / _API_KEY).
    #[arg(long)]
    pub describe: Option<String>,
    /// Instruct stage: templates (offline) or llm (LELAN_LLM_ENDPOINT / _MODEL / _API_KEY).
    #[arg(long, default_value = "templates")]
    pub instruct: String,
    /// Degrade the inputs: relative depth noise.
    #[arg(long, default_value_t = 0.0)]
    pub depth_noise: f32,
    /// Degrade the inputs: depth scale error (e.g. 1.1).
    #[arg(long, default_value_t = 0.0)]
    pub depth_scale: f32,
    /// Degrade the inputs: erode masks by this many pixels.
    #[arg(long, default_value_t = 0)]
    pub erode_px: usize,
    /// Degrade the inputs: probability of merging a segment with the next.
    #[arg(long, default_value_t = 0.0)]
    pub merge: f32,
    /// Degrade the inputs: probability of a wrong colour in a description.
    #[arg(long, default_value_t = 0.0)]
    pub wrong_attributes: f32,
}

impl Default for StageArgs {
    fn default() -> Self {
        Self {
            segments: None,
            depth: None,
            depth_format: "png-mm".into(),
            describe: None,
            instruct: "templates".into(),
            depth_noise: 0.0,
            depth_scale: 0.0,
            erode_px: 0,
            merge: 0.0,
            wrong_attributes: 0.0,
        }
    }
}

/// Arguments of `lelan label`.
#[derive(clap::Args, Debug)]
pub struct LabelArgs {
    /// Simulator walks (folders with walk.json); their truth masks, depth and attributes are
    /// the default segment, depth and describe stages.
    #[arg(long, num_args = 1.., value_delimiter = ',')]
    pub walk: Vec<PathBuf>,
    /// A folder of frames (PNG/JPEG; sub-folders are sequences), with --camera.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// camera.json of --frames or --bag (model, fx, fy, cx, cy, width, height, height_m,
    /// pitch_down_deg).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// A rosbag2 recording (MCAP): the frames of --image-topic (and the depth of
    /// --depth-topic, when given) are written to --bag-extract as a folder of frames (and of
    /// 16-bit millimetre depth PNGs), then labeled as --frames would be, with --camera.
    #[arg(long, conflicts_with = "frames")]
    pub bag: Option<PathBuf>,
    /// Camera topic of --bag (`sensor_msgs/Image` or `CompressedImage`).
    #[arg(long, default_value = "/camera/image_raw")]
    pub image_topic: String,
    /// Depth topic of --bag (`sensor_msgs/Image`, 16UC1 mm or 32FC1 m): each frame takes the
    /// depth image nearest in stamp, within 50 ms; it is the depth stage unless --depth is given.
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// Where --bag's frames are written (default: beside --out, `<out>.bag`).
    #[arg(long)]
    pub bag_extract: Option<PathBuf>,
    /// The stages and how their inputs are degraded.
    #[command(flatten)]
    pub stages: StageArgs,
    /// Thresholds and teacher settings (TOML; every field optional).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output dataset folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Label only shard i of n (every n-th frame from i).
    #[arg(long, default_value = "0/1")]
    pub shard: String,
    /// Frame images as jpg or png.
    #[arg(long, default_value = "jpg")]
    pub image_format: String,
    /// Print label quality against the walks' ground truth at the end.
    #[arg(long)]
    pub quality: bool,
    /// Teachers another planner wrote: <stem>.json, a list of {"bbox": [t, b, l, r],
    /// "teacher": [[forward, left] × 8]} (normalised by 0.12 m), replacing ours where a box
    /// overlaps a label's by IoU ≥ 0.5.
    #[arg(long)]
    pub teachers: Option<PathBuf>,
    /// Stop at the first frame that cannot be read or labeled (default: skip it, count it,
    /// report it at the end).
    #[arg(long)]
    pub strict: bool,
}

impl StageArgs {
    /// The stages these arguments choose.
    fn choice(&self) -> anyhow::Result<StageChoice> {
        let depth = match &self.depth {
            None => None,
            Some(dir) => Some((
                dir.clone(),
                match self.depth_format.as_str() {
                    "png-mm" => DepthFormat::PngMillimetres,
                    "npy" => DepthFormat::NpyMetres,
                    other => bail!("unknown --depth-format {other:?}; png-mm or npy"),
                },
            )),
        };
        let describe = match self.describe.as_deref() {
            None => None,
            Some("attributes") => Some(DescribeChoice::Attributes),
            Some("vlm") => Some(DescribeChoice::Vlm),
            Some(other) => bail!("unknown --describe {other:?}; attributes or vlm"),
        };
        let instruct = match self.instruct.as_str() {
            "templates" => InstructChoice::Templates,
            "llm" => InstructChoice::Llm,
            other => bail!("unknown --instruct {other:?}; templates or llm"),
        };
        Ok(StageChoice {
            segments: self.segments.clone(),
            depth,
            describe,
            instruct,
            degradation: Degradation {
                depth_noise: self.depth_noise,
                depth_scale: self.depth_scale,
                erode_px: self.erode_px,
                merge_probability: self.merge,
                wrong_attribute_probability: self.wrong_attributes,
                seed: 0,
            },
        })
    }
}

/// Runs `lelan label`.
pub fn run(a: LabelArgs) -> anyhow::Result<()> {
    let shard = Shard::parse(&a.shard).map_err(anyhow::Error::msg)?;
    let config: LabelConfig = match &a.config {
        Some(p) => toml::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        None => LabelConfig::default(),
    };
    let mut a = a;
    if let Some(bag) = a.bag.clone() {
        let dir = a.bag_extract.clone().unwrap_or_else(|| {
            let mut d = a.out.clone().into_os_string();
            d.push(".bag");
            PathBuf::from(d)
        });
        let (frames, depth) = extract_bag(&bag, &a.image_topic, a.depth_topic.as_deref(), &dir)?;
        a.frames = Some(frames);
        if a.stages.depth.is_none()
            && let Some(depth) = depth
        {
            a.stages.depth = Some(depth);
            a.stages.depth_format = "png-mm".into();
        }
    }
    let choice = a.stages.choice()?;
    let mut inputs = Vec::new();
    let mut items = Vec::new();
    for root in &a.walk {
        let walk = Walk::open(root)?;
        items.extend(walk_items(&walk, inputs.len()));
        inputs.push(LabelInput {
            camera: walk.record.camera.clone(),
            walk: Some(walk),
        });
    }
    if let Some(root) = &a.frames {
        let path = a
            .camera
            .as_ref()
            .context("--frames and --bag need --camera camera.json")?;
        let camera: CameraSpec = serde_json::from_str(
            &std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("parsing {}", path.display()))?;
        camera.camera_model()?;
        items.extend(folder_items(root, inputs.len())?);
        inputs.push(LabelInput { camera, walk: None });
    }
    if items.is_empty() {
        bail!(
            "nothing to label: give --walk DIR, --frames DIR --camera FILE or --bag FILE --camera FILE"
        );
    }
    let format = match a.image_format.as_str() {
        "jpg" | "jpeg" => ImageFormat::Jpeg,
        "png" => ImageFormat::Png,
        other => bail!("unknown --image-format {other:?}; jpg or png"),
    };
    let mut writer = ShardWriter::open(&a.out, shard, format)?;
    if writer.truncated_bytes > 0 {
        eprintln!(
            "resuming: cut a partial last line ({} bytes) left by an interrupted run",
            writer.truncated_bytes
        );
    }
    let job = LabelJob {
        inputs: &inputs,
        items: &items,
        config: &config,
        teachers: a.teachers.as_deref(),
        strict: a.strict,
        quality: a.quality,
    };
    let mine = job.shard_items(shard);
    let already = mine
        .iter()
        .filter(|i| writer.is_done(&i.sequence, i.index))
        .count();
    eprintln!(
        "labeling {} frames (shard {}/{}; {already} already done) into {}",
        mine.len(),
        shard.index,
        shard.count,
        a.out.display()
    );
    let mut stage_sets = inputs
        .iter()
        .map(|i| build_stages(&choice, i))
        .collect::<Result<Vec<_>, _>>()?;
    let bar = if std::io::stderr().is_terminal() {
        ProgressBar::new(mine.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {per_sec}, eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(already as u64);
    let t = Instant::now();
    let report = job.run(&mut stage_sets, &mut writer, shard, |p| {
        bar.inc(1);
        if bar.is_hidden() && (p.position % 100 == 0 || p.position == p.total) {
            eprintln!(
                "  {}/{} frames, {} objects, {:.1} frames/s",
                p.position,
                p.total,
                p.objects,
                p.labeled as f64 / t.elapsed().as_secs_f64()
            );
        }
    });
    bar.finish_and_clear();
    let report = report?;
    println!(
        "labeled {} frames ({} objects; dropped {:?}) in {:.1} s; shard has {} frames",
        report.labeled,
        report.objects,
        report.dropped,
        t.elapsed().as_secs_f64(),
        writer.len()
    );
    if !report.skipped.is_empty() {
        println!(
            "skipped {} frames that could not be read or labeled (--strict stops at the first):",
            report.skipped.len()
        );
        for s in report.skipped.iter().take(20) {
            println!("  {s}");
        }
    }
    if a.quality {
        println!("quality: {}", report.quality.summary());
    }
    Ok(())
}

/// Arguments of `lelan data stats`.
#[derive(clap::Args, Debug)]
pub struct StatsArgs {
    /// Dataset folder (our format).
    pub dir: PathBuf,
    /// Where to write the noun bar chart.
    #[arg(long, default_value = "nouns.png")]
    pub out: PathBuf,
    /// Re-hash every image against its checksum.
    #[arg(long)]
    pub verify: bool,
    /// Nouns in the chart.
    #[arg(long, default_value_t = 20)]
    pub top: usize,
}

/// Runs `lelan data stats`.
pub fn stats(a: StatsArgs) -> anyhow::Result<()> {
    let report = read_dataset(&a.dir, a.verify, false)?;
    let objects: usize = report.records.iter().map(|r| r.objects.len()).sum();
    let prompts: usize = report
        .records
        .iter()
        .flat_map(|r| &r.objects)
        .map(|o| o.prompts.len())
        .sum();
    let teachers = report
        .records
        .iter()
        .flat_map(|r| &r.objects)
        .filter(|o| o.teacher.is_some())
        .count();
    let mut nouns = BTreeMap::<String, usize>::new();
    for o in report.records.iter().flat_map(|r| &r.objects) {
        *nouns
            .entry(noun_of(&o.description).to_string())
            .or_default() += 1;
    }
    let mut top: Vec<(String, f64)> = nouns.iter().map(|(n, c)| (n.clone(), *c as f64)).collect();
    top.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
    top.truncate(a.top);
    println!(
        "{}: {} frames, {objects} objects ({teachers} with a teacher), {prompts} prompts, {} nouns; {} bad lines, {} bad images{}",
        a.dir.display(),
        report.frames.len(),
        nouns.len(),
        report.bad_lines.len(),
        report.bad_images.len(),
        if a.verify {
            " (checksums verified)"
        } else {
            ""
        }
    );
    for (n, c) in &top {
        println!("  {c:>6.0}  {n}");
    }
    let title = format!("objects per noun, {} frames", report.frames.len());
    crate::charts::save(&crate::charts::bar_chart(&title, &top)?, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// `lelan bench --labels`: films walks in training worlds (robot pinhole, robot fisheye,
/// human), labels them with clean and with degraded inputs, and prints the quality table.
pub fn quality_bench() -> anyhow::Result<()> {
    use lelan_data::batch::SampleRng;
    use lelan_sim::walk::{Carrier, film, write_walk};
    use lelan_sim::world::{SceneKind, Split, World};
    let root = std::env::temp_dir().join(format!("lelan-label-bench-{}", std::process::id()));
    let degraded = Degradation {
        depth_noise: 0.05,
        depth_scale: 1.1,
        erode_px: 2,
        merge_probability: 0.2,
        wrong_attribute_probability: 0.2,
        // `lelan label`'s seed: the table's figures are those of what `lelan label` does.
        seed: 0,
    };
    println!(
        "label quality on simulator walks (4 walks × 40 frames per camera, 224×224, training worlds)"
    );
    println!(
        "degraded = depth noise 5 %, depth scale 1.1, masks eroded 2 px, 20 % merged, 20 % wrong colours"
    );
    println!(
        "{:<26} {:<9} {:>7} {:>13} {:>15} {:>14} {:>10}",
        "camera", "inputs", "frames", "objects kept", "err to centre", "err to ideal", "prompts ok"
    );
    for (name, carrier, fisheye) in [
        ("robot pinhole 75–100°", Carrier::Robot, Some(false)),
        ("robot fisheye 170–200°", Carrier::Robot, Some(true)),
        ("human pinhole 60–80°", Carrier::Human, None),
    ] {
        let mut walks = Vec::new();
        for k in 0..4u64 {
            let world = World::generate(100 + k, Split::Train, SceneKind::ALL[k as usize % 4]);
            let mut rng = SampleRng(k * 31 + 7);
            let rig = carrier.random_rig_with(&mut rng, 224, 224, fisheye);
            let frames = film(&world, &rig, carrier, 40, 0.5, &mut rng);
            let dir = root.join(format!(
                "{}-{k}",
                name.split(' ').take(2).collect::<Vec<_>>().join("-")
            ));
            write_walk(&dir, &world, &rig, carrier, 0.5, &frames)?;
            walks.push(dir);
        }
        for (label, d) in [
            ("clean", Degradation::default()),
            ("degraded", degraded.clone()),
        ] {
            let q = label_walks_quality(&walks, &d)?;
            let m = |v: Option<f64>| v.map_or("–".into(), |v| format!("{v:.3} m"));
            println!(
                "{name:<26} {label:<9} {:>7} {:>13} {:>15} {:>14} {:>10}",
                q.frames,
                format!("{}/{} ({:.2})", q.matched, q.visible, q.kept_fraction()),
                m(q.median_error_to_centre_m()),
                m(q.median_error_to_ideal_m()),
                format!("{:.2}", q.prompt_validity())
            );
        }
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(())
}

/// Writes a bag's camera frames to `<dir>/frames/<index>.png` and, with a depth topic, the
/// depth nearest each frame in stamp (within 50 ms) to `<dir>/depth/<index>.png` (16-bit
/// millimetres). Returns the two folders.
fn extract_bag(
    bag: &std::path::Path,
    image_topic: &str,
    depth_topic: Option<&str>,
    dir: &std::path::Path,
) -> anyhow::Result<(PathBuf, Option<PathBuf>)> {
    let bag = lelan_ros2::bag::Bag::open(bag)?;
    let frames_dir = dir.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("creating {}", frames_dir.display()))?;
    let mut stamps = Vec::new();
    let n = bag.for_each_frame(image_topic, |f| {
        let file = frames_dir.join(format!("{:06}.png", f.index));
        f.rgb.save(&file).map_err(|e| {
            lelan_ros2::Ros2Error::Config(format!("writing {}: {e}", file.display()))
        })?;
        stamps.push(f.stamp_s);
        Ok(())
    })?;
    eprintln!(
        "extracted {n} frames of {image_topic} to {}",
        frames_dir.display()
    );
    let Some(topic) = depth_topic else {
        return Ok((frames_dir, None));
    };
    let depth_dir = dir.join("depth");
    std::fs::create_dir_all(&depth_dir)
        .with_context(|| format!("creating {}", depth_dir.display()))?;
    // Two passes, so that only one depth image is in memory at a time: the stamps, then the
    // images nearest the frames.
    let mut depth_stamps = Vec::new();
    bag.for_each_depth(topic, |d| {
        depth_stamps.push(d.stamp_s);
        Ok(())
    })?;
    // For each depth image, the frames it is nearest to (within 50 ms).
    let mut wanted: Vec<Vec<usize>> = vec![Vec::new(); depth_stamps.len()];
    let mut matched = 0;
    for (k, s) in stamps.iter().enumerate() {
        let nearest = depth_stamps
            .iter()
            .enumerate()
            .map(|(i, d)| (i, (s - d).abs()))
            .filter(|(_, gap)| *gap <= 0.05)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, _)) = nearest {
            wanted[i].push(k);
            matched += 1;
        }
    }
    bag.for_each_depth(topic, |d| {
        for k in &wanted[d.index] {
            let file = depth_dir.join(format!("{k:06}.png"));
            d.mm.save(&file).map_err(|e| {
                lelan_ros2::Ros2Error::Config(format!("writing {}: {e}", file.display()))
            })?;
        }
        Ok(())
    })?;
    eprintln!(
        "extracted {} depth images of {topic}; {matched} of {} frames have one within 50 ms",
        depth_stamps.len(),
        stamps.len()
    );
    Ok((frames_dir, Some(depth_dir)))
}
