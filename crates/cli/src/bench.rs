//! `lelan bench`: forward latency and achieved GFLOP/s, per stage, median after warm-up.
//! Timings are printed, never asserted: the machines are shared and noisy.

use std::time::Instant;

use burn::tensor::{Device, Tensor};
use lelan_cpu::{CpuPolicy, PrepareOptions};
use lelan_model::flops::forward_flops;
use lelan_model::{LelanConfig, LelanPolicy, PolicyInput};

/// Arguments of `lelan bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Preset to time (official, official_col, tiny, tiny_col).
    #[arg(long, default_value = "official")]
    preset: String,
    /// Batch sizes.
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    batch: Vec<usize>,
    /// Backends (flex, ndarray, wgpu; those compiled in).
    #[arg(long, value_delimiter = ',', default_value = "flex")]
    backend: Vec<String>,
    /// Timed runs per measurement (the median is reported).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Untimed warm-up runs.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Also time each stage of the network separately.
    #[arg(long)]
    stages: bool,
    /// Time the CLIP ViT-B/32 text tower instead (random weights): real-length vs 77 tokens vs
    /// the prompt cache, on this prompt.
    #[arg(long, num_args = 0..=1, default_missing_value = "go to the white and grey chair")]
    text: Option<String>,
    /// Time training steps instead (random inputs, AdamW, J_pose + J_smooth): samples per
    /// second with the forward and backward shares, for --preset at --batch.
    #[arg(long)]
    train: bool,
    /// Time `act` end to end instead (PNG decode → resize → cached prompt → network →
    /// controller) for the presets given with --preset (comma-separated).
    #[arg(long)]
    act: bool,
    /// Time each convolution of the preset's FiLM network alone instead: burn's stock conv2d,
    /// our lowering of it (`lelan_model::vision::conv2d_lowered`), and a plain matmul of the
    /// same FLOPs (the gemm's own rate on that shape).
    #[arg(long)]
    layers: bool,
    /// Measure label quality on simulator walks instead: pose error, objects kept and prompt
    /// validity for pinhole, fisheye and human-height cameras, clean and degraded inputs.
    #[arg(long)]
    labels: bool,
}

impl BenchArgs {
    /// Whether these arguments time training steps (`--train`).
    pub fn times_training(&self) -> bool {
        self.train
    }
}

fn train(args: &BenchArgs) -> anyhow::Result<()> {
    use lelan_model::{pose_objective, smooth_objective};
    for backend in &args.backend {
        let device = crate::backend::device(backend)?.autodiff();
        for name in args.preset.split(',') {
            let config = LelanConfig::preset(name)
                .ok_or_else(|| anyhow::anyhow!("unknown preset `{name}`"))?;
            for &batch in &args.batch {
                let mut policy = config.init(&device);
                // Each path with the optimiser `lelan train` gives it: burn's AdamW with the
                // modules, the fused host AdamW with the host FiLM path.
                let mut optims = [false, true].map(|host| lelan_train::path_optimizer(host, 0.01));
                let x = input(&config, batch, &device);
                let target = Tensor::<2>::random(
                    [batch, 2],
                    burn::tensor::Distribution::Normal(0.0, 1.0),
                    &device,
                );
                // Both paths on the same weights, alternating in every round, so their ratio
                // is measured under the same machine load.
                let loss = |out: &lelan_model::PolicyOutput| {
                    pose_objective(&out.trajectory, target.clone())
                        + smooth_objective(out.v_mps.clone(), out.w_radps.clone())
                };
                let mut times = [[Vec::new(), Vec::new()], [Vec::new(), Vec::new()]];
                // The host path's row matrices, kept across rounds as the trainer keeps them.
                let rows = std::sync::Arc::new(lelan_cpu::Scratch::default());
                // The machine's own rate in the same rounds: one product of the shape that
                // carries most of a step, the residual 3×3 convs' rows × weight at this batch.
                let plain = crate::backend::device(backend)?;
                let side = lelan_model::flops::residual_side(&config);
                let c = config.film.channels;
                let [m, k, n] = [batch * side * side, c * 9, c];
                let random = |shape: [usize; 2]| {
                    Tensor::<2>::random(shape, burn::tensor::Distribution::Normal(0.0, 1.0), &plain)
                };
                let (a, b) = (random([m, k]), random([k, n]));
                let mut gemm_s = Vec::new();
                for run in 0..args.runs + args.warmup {
                    let t = Instant::now();
                    finish(a.clone().matmul(b.clone()));
                    if run >= args.warmup {
                        gemm_s.push(t.elapsed().as_secs_f64());
                    }
                    for (path, times) in times.iter_mut().enumerate() {
                        let t0 = Instant::now();
                        // The forward ends when the loss is read back.
                        let mut t1 = t0;
                        let grads = lelan_train::forward_backward(
                            &policy,
                            &policy,
                            x.clone(),
                            path == 1,
                            &rows,
                            |out| {
                                let loss = loss(out);
                                let _ = loss.clone().into_scalar::<f32>();
                                t1 = Instant::now();
                                loss
                            },
                        )
                        .map_err(|e| anyhow::anyhow!(e))?;
                        policy = optims[path].step(1e-4, policy, grads);
                        finish(policy.head.layers[0].weight.val());
                        let t2 = Instant::now();
                        if run >= args.warmup {
                            times[0].push((t1 - t0).as_secs_f64());
                            times[1].push((t2 - t0).as_secs_f64());
                        }
                    }
                }
                let median = |v: &mut Vec<f64>| {
                    v.sort_by(f64::total_cmp);
                    v[v.len() / 2]
                };
                let mut totals = [0.0; 2];
                for (path, [fwd, total]) in times.iter_mut().enumerate() {
                    let (f, t) = (median(fwd), median(total));
                    totals[path] = t;
                    println!(
                        "train {name:<12} {backend} batch {batch:>3} {:<26} {:>7.1} samples/s ({:.0} ms per step; forward {:.0}%, backward + AdamW {:.0}%)",
                        ["modules (burn autodiff)", "host FiLM (forward_taped)"][path],
                        batch as f64 / t,
                        t * 1e3,
                        100.0 * f / t,
                        100.0 * (t - f) / t
                    );
                }
                println!(
                    "train {name:<12} {backend} batch {batch:>3}: host FiLM {:.2}× the modules (same run, interleaved)",
                    totals[0] / totals[1]
                );
                let step = lelan_model::flops::training_step_flops(&config) * batch as f64;
                let gemm = 2.0 * (m * k * n) as f64 / median(&mut gemm_s);
                println!(
                    "train {name:<12} {backend} batch {batch:>3}: a step is {:.1} GFLOP; modules {:.1}, host FiLM {:.1} GFLOP/s; the gemm alone on [{m} × {k}]·[{k} × {n}] {:.1} GFLOP/s in the same rounds, so the host FiLM step runs at {:.2} of it",
                    step / 1e9,
                    step / totals[0] / 1e9,
                    step / totals[1] / 1e9,
                    gemm / 1e9,
                    step / totals[1] / gemm
                );
            }
        }
    }
    Ok(())
}

use lelan_infer::HISTORY_TICKS;

/// A robot's drive for `bench --act`: one distinct 640×480 PNG per call, each decoded when
/// it is the current frame and kept as RGB for the call that takes it as history
/// ([`HISTORY_TICKS`] later; the first frame until then, as the official node's buffer starts).
struct Drive {
    pngs: Vec<Vec<u8>>,
    tick: std::cell::Cell<usize>,
    decoded: std::cell::RefCell<Vec<image::RgbImage>>,
}

impl Drive {
    fn new(calls: usize) -> anyhow::Result<Self> {
        let pngs = (0..calls)
            .map(|t| {
                let frame = image::ImageBuffer::from_fn(640, 480, |x, y| {
                    let x = x as usize + 5 * t;
                    image::Rgb([
                        (x % 256) as u8,
                        (y % 256) as u8,
                        ((x * y as usize) % 256) as u8,
                    ])
                });
                let mut png = Vec::new();
                frame.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
                Ok(png)
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Self {
            pngs,
            tick: 0.into(),
            decoded: Vec::new().into(),
        })
    }

    /// Decodes the next frame and calls `act(current, history)` (history only if
    /// `with_history`).
    fn step(
        &self,
        with_history: bool,
        act: impl FnOnce(&image::RgbImage, Option<&image::RgbImage>),
    ) {
        let t = self.tick.get();
        self.tick.set(t + 1);
        let Ok(rgb) = image::load_from_memory(&self.pngs[t % self.pngs.len()]) else {
            return;
        };
        let mut decoded = self.decoded.borrow_mut();
        decoded.push(rgb.to_rgb8());
        let (current, past) = Self::frames(t);
        act(&decoded[current], with_history.then_some(&decoded[past]));
    }

    /// Where the current and the history frame of call `t` are in `decoded`.
    fn frames(t: usize) -> (usize, usize) {
        (t, t.saturating_sub(HISTORY_TICKS))
    }
}

fn act(args: &BenchArgs) -> anyhow::Result<()> {
    use lelan_infer::{Controller, ControllerConfig, Policy};
    use lelan_model::text::{ClipTextConfig, ClipTokenizer, PromptEncoder};
    let prompt = "go to the white and grey chair";
    let calls = args.warmup.max(1) + args.runs;
    for backend in &args.backend {
        let device = crate::backend::device(backend)?;
        for name in args.preset.split(',') {
            let config = LelanConfig::preset(name)
                .ok_or_else(|| anyhow::anyhow!("unknown preset `{name}`"))?;
            let text_config = if config.text_dim == 512 {
                ClipTextConfig::vit_b32()
            } else {
                ClipTextConfig::tiny()
            };
            let tower = text_config.init(&device);
            let text =
                || PromptEncoder::new(ClipTokenizer::openai(), tower.clone(), device.clone());
            let network = config.init(&device);
            let policy = Policy::from_parts(config.clone(), network.clone(), text(), &device)?;
            let uncached =
                Policy::from_parts(config.clone(), network, text(), &device)?.with_history_cache(0);
            let (policy, uncached) = if crate::backend::is_cpu(backend) {
                (policy.prepare_for_cpu()?, uncached.prepare_for_cpu()?)
            } else {
                (policy, uncached)
            };
            let history = config.history.is_some();
            let prepared = if policy.is_prepared_for_cpu() {
                ", prepared encoders"
            } else {
                ""
            };
            let drives = [Drive::new(calls)?, Drive::new(calls)?];
            let controller = std::cell::RefCell::new(Controller::new(ControllerConfig::default()));
            let run = |policy: &Policy, drive: &Drive| {
                drive.step(history, |rgb, past| {
                    if let Ok(action) = policy.act_rgb(rgb, past, prompt) {
                        let _ = controller
                            .borrow_mut()
                            .tick(0.0, Some(&action.prediction(0.0)));
                    }
                });
            };
            let per_call = |(med, min): (f64, f64)| {
                format!(
                    "{med:>8.2} ms per call (median of {}; min {min:.2})",
                    args.runs
                )
            };
            if !history {
                let [kept] = interleaved(args, &device, [&|| run(&policy, &drives[0])]);
                println!(
                    "act {name:<12} on {backend}: {}, 640×480 PNG in, prompt cached{prepared}",
                    per_call(kept)
                );
                continue;
            }
            let [kept, fresh] = interleaved(
                args,
                &device,
                [&|| run(&policy, &drives[0]), &|| run(&uncached, &drives[1])],
            );
            let stats = policy.history_cache_stats();
            println!(
                "act {name:<12} on {backend}: {}, 640×480 PNG in, prompt cached{prepared}, \
                 history frame {HISTORY_TICKS} ticks old with its token kept \
                 ({} of {calls} history frames found kept)",
                per_call(kept),
                stats.hits,
            );
            println!(
                "act {name:<12} on {backend}: {}, the same without the token cache \
                 (both frames encoded every tick): {:.2}× the time",
                per_call(fresh),
                fresh.0 / kept.0
            );
            // The two paths on the same tick: the kept token against a fresh batch of two.
            let decoded = drives[0].decoded.borrow();
            let (current, past) = Drive::frames(calls - 1);
            let same = |p: &Policy| p.act_rgb(&decoded[current], Some(&decoded[past]), prompt);
            let (a, b) = (same(&policy)?, same(&uncached)?);
            let gap = a
                .v_mps
                .iter()
                .chain(&a.w_radps)
                .zip(b.v_mps.iter().chain(&b.w_radps))
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max);
            println!("    cached and uncached commands on the same tick differ by at most {gap:e}");
        }
    }
    Ok(())
}

fn text(prompt: &str, args: &BenchArgs) -> anyhow::Result<()> {
    use lelan_model::text::{ClipTextConfig, ClipTokenizer, Padding, PromptEncoder};
    for backend in &args.backend {
        let device = crate::backend::device(backend)?;
        let tower = ClipTextConfig::vit_b32().init(&device);
        let encoder = PromptEncoder::new(ClipTokenizer::openai(), tower, device.clone());
        let tokenizer = encoder.tokenizer().expect("a CLIP encoder");
        let tower = encoder.tower().expect("a CLIP encoder");
        let tokens = tokenizer.tokenize(prompt);
        println!(
            "CLIP ViT-B/32 text tower on {backend}, prompt {prompt:?} ({} tokens), median of {} runs",
            tokens.ids.len(),
            args.runs
        );
        let one = std::slice::from_ref(&tokens);
        let (real, _) = median_ms(args.runs, args.warmup, &device, || {
            finish(tower.forward(one, Padding::RealLength, &device))
        });
        let (full, _) = median_ms(args.runs, args.warmup, &device, || {
            finish(tower.forward(one, Padding::FullContext, &device))
        });
        let (cached, _) = median_ms(args.runs, args.warmup, &device, || {
            if let Ok(e) = encoder.encode(prompt) {
                finish(e.feature)
            }
        });
        println!(
            "  real length ({:>2} tokens): {real:>8.2} ms per prompt",
            tokens.ids.len()
        );
        println!(
            "  full context (77 tokens): {full:>8.2} ms per prompt   ({:.1}x the real-length time)",
            full / real
        );
        println!("  prompt cache hit:        {cached:>8.3} ms per prompt");
    }
    Ok(())
}

fn median_ms(runs: usize, warmup: usize, device: &Device, mut f: impl FnMut()) -> (f64, f64) {
    for _ in 0..warmup {
        f();
    }
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            let _ = device.sync();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], times[0])
}

/// Median and minimum ms of each of `runs`, run in turn within every round (the order
/// rotating), so that a shared machine's drift falls on all of them alike.
fn interleaved<const N: usize>(
    args: &BenchArgs,
    device: &Device,
    runs: [&dyn Fn(); N],
) -> [(f64, f64); N] {
    let mut times: [Vec<f64>; N] = std::array::from_fn(|_| Vec::new());
    for round in 0..args.warmup + args.runs {
        for k in 0..N {
            let i = (k + round) % N;
            let t = Instant::now();
            runs[i]();
            let _ = device.sync();
            if round >= args.warmup {
                times[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    times.map(|mut t| {
        t.sort_by(f64::total_cmp);
        (t[t.len() / 2], t[0])
    })
}

/// The prepared path's stages: median ms per frame of each kind of work, and GFLOP/s.
fn prepared_stages(
    (prepared, policy): (&lelan_cpu::PreparedFilm, &LelanPolicy),
    x: &PolicyInput,
    flops: &lelan_model::flops::StageFlops,
    (args, device): (&BenchArgs, &Device),
) {
    let [batch, ..] = x.image.dims();
    let mut profiles = Vec::new();
    for round in 0..args.warmup + args.runs {
        let (_, p) = prepared.forward_profiled(x.image.clone(), x.text.clone());
        if round >= args.warmup {
            profiles.push(p);
        }
    }
    let features = prepared.forward(x.image.clone(), x.text.clone());
    let tokens = policy
        .history
        .as_ref()
        .zip(x.history.clone())
        .map(|(h, frames)| h.forward(frames));
    let (rest, _) = median_ms(args.runs, args.warmup, device, || {
        finish(
            policy
                .forward_from_tokens(features.clone(), tokens.clone())
                .v_mps,
        )
    });
    let median = |f: &dyn Fn(&lelan_cpu::FilmProfile) -> f64| {
        let mut v: Vec<f64> = profiles.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2] * 1e3 / batch as f64
    };
    println!(
        "    prepared path, per frame: {:<22} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9}",
        "stage", "rows ms", "matmul", "fused", "total", "GFLOP/s", "matmul GF"
    );
    type Pick = fn(&lelan_cpu::FilmProfile) -> lelan_cpu::StageTimes;
    let rows: [(&str, f64, Pick); 3] = [
        ("stem (3 convs)", flops.film_stem, |p| p.stem),
        (
            "residual (+ generator)",
            flops.film_residual + flops.film_generator,
            |p| p.residual,
        ),
        ("deep convs", flops.film_deep, |p| p.deep),
    ];
    for (name, f, pick) in rows {
        let (r, m, u, t) = (
            median(&|p| pick(p).rows_s),
            median(&|p| pick(p).matmul_s),
            median(&|p| pick(p).fused_s),
            median(&|p| pick(p).total_s()),
        );
        println!(
            "    {:<26} {name:<22} {r:>8.2} {m:>8.2} {u:>8.2} {t:>8.2} {:>9.1} {:>9.1}",
            "",
            f / (t * 1e6),
            f / (m * 1e6)
        );
    }
    println!(
        "    {:<26} {:<22} {:>35.2} ms/frame (median)",
        "",
        "token, transformer, head",
        rest / batch as f64
    );
}

/// Forces a lazy backend to finish by reading one value back.
fn finish<const D: usize>(t: Tensor<D>) {
    let _ = t.flatten::<1>(0, D - 1).narrow(0, 0, 1).into_data();
}

fn input(config: &LelanConfig, batch: usize, device: &Device) -> PolicyInput {
    let s = config.image_size_px;
    PolicyInput {
        image: Tensor::random(
            [batch, 3, s, s],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            device,
        ),
        text: Tensor::random(
            [batch, config.text_dim],
            burn::tensor::Distribution::Normal(0.0, 0.3),
            device,
        ),
        history: config.history.as_ref().map(|h| {
            let f = h.context_frames + 1;
            Tensor::random(
                [batch, 3 * f, h.image_size_px, h.image_size_px],
                burn::tensor::Distribution::Normal(0.0, 1.0),
                device,
            )
        }),
    }
}

/// A named stage, its FLOPs per sample, and a closure that runs it once.
type Stage<'a> = (&'static str, f64, Box<dyn Fn() + 'a>);

fn stages(
    policy: &LelanPolicy,
    config: &LelanConfig,
    batch: usize,
    args: &BenchArgs,
    device: &Device,
) {
    let flops = forward_flops(config);
    let x = input(config, batch, device);
    let film = policy.film.film_parameters(x.text.clone());
    let stem = policy.film.stem_forward(x.image.clone());
    let res = policy.film.residual_forward(stem.clone(), film.clone());
    let rows: Vec<Stage<'_>> = vec![
        (
            "FiLM generator",
            flops.film_generator,
            Box::new(|| finish(policy.film.film_parameters(x.text.clone()))),
        ),
        (
            "FiLM stem (3 convs)",
            flops.film_stem,
            Box::new(|| finish(policy.film.stem_forward(x.image.clone()))),
        ),
        (
            "FiLM residual blocks",
            flops.film_residual,
            Box::new(|| finish(policy.film.residual_forward(stem.clone(), film.clone()))),
        ),
        (
            "FiLM deep convs + token",
            flops.film_deep,
            Box::new(|| {
                finish(
                    policy
                        .film_projection
                        .forward(policy.film.deep_forward(res.clone())),
                )
            }),
        ),
    ];
    for (name, f, run) in rows {
        let (med, _) = median_ms(args.runs, args.warmup, device, &run);
        println!(
            "    {name:<26} {:>8.2} ms/frame  {:>6.1} GFLOP/s",
            med / batch as f64,
            f * batch as f64 / (med * 1e6)
        );
    }
    let rest = flops.history + flops.transformer + flops.head;
    println!(
        "    {:<26} {:>8} {:>17.3} GFLOP/frame",
        "history+transformer+head",
        "",
        rest / 1e9
    );
}

/// Runs the command.
pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs > 0, "--runs must be at least 1");
    if let Some(prompt) = &args.text {
        return text(prompt, &args);
    }
    if args.act {
        return act(&args);
    }
    if args.train {
        return train(&args);
    }
    if args.layers {
        return layers(&args);
    }
    if args.labels {
        return crate::label::quality_bench();
    }
    let config = LelanConfig::preset(&args.preset).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown preset `{}` (one of {:?})",
            args.preset,
            LelanConfig::PRESETS
        )
    })?;
    let flops = forward_flops(&config).total();
    println!(
        "preset {} ({}×{} input), {:.3} GFLOP per frame; median of {} runs after {} warm-up",
        config.name,
        config.image_size_px,
        config.image_size_px,
        flops / 1e9,
        args.runs,
        args.warmup
    );
    for backend in &args.backend {
        let device = crate::backend::device(backend)?;
        let policy = config.init(&device);
        // The same weights, every convolution on burn's own conv2d.
        let stock = LelanPolicy {
            film: policy.film.clone().with_stock_conv(true),
            ..policy.clone()
        };
        let prepared = policy.prepare()?;
        let winograd = policy.prepare_with(PrepareOptions { winograd: true })?;
        for &batch in &args.batch {
            let x = input(&config, batch, &device);
            let prepared_forward = || finish(policy.forward_prepared(&prepared, x.clone()).v_mps);
            let [prep, routes, stock] = interleaved(
                &args,
                &device,
                [
                    &prepared_forward,
                    &|| finish(policy.forward(x.clone()).v_mps),
                    &|| finish(stock.forward(x.clone()).v_mps),
                ],
            );
            let per_frame = |ms: f64| ms / batch as f64;
            let rate = |ms: f64| flops * batch as f64 / (ms * 1e6);
            println!(
                "{backend:<8} batch {batch:>3}: prepared (Policy::prepare_for_cpu) {:>12.2} ms/frame (median; min {:.2}), {:>6.1} GFLOP/s",
                per_frame(prep.0),
                per_frame(prep.1),
                rate(prep.0),
            );
            // Alone, as a robot runs it: caches and kept buffers warm from its own last call.
            let alone = median_ms(args.runs, args.warmup, &device, prepared_forward);
            println!(
                "{:<18} {:<21} {:>7.2} ms/frame (min {:.2}), {:>6.1} GFLOP/s",
                "",
                "prepared, run alone",
                per_frame(alone.0),
                per_frame(alone.1),
                rate(alone.0),
            );
            // The opt-in Winograd residual convolutions (PrepareOptions), alone and against
            // the default path in the same rounds.
            let winograd_forward = || finish(policy.forward_prepared(&winograd, x.clone()).v_mps);
            let fast = median_ms(args.runs, args.warmup, &device, winograd_forward);
            let [rows, wino] = interleaved(&args, &device, [&prepared_forward, &winograd_forward]);
            println!(
                "{:<18} {:<21} {:>7.2} ms/frame (min {:.2}), {:>6.1} GFLOP/s alone; interleaved \
                 {:.2} against the default's {:.2} ({:.2}x)",
                "",
                "prepared + Winograd",
                per_frame(fast.0),
                per_frame(fast.1),
                rate(fast.0),
                per_frame(wino.0),
                per_frame(rows.0),
                rows.0 / wino.0,
            );
            if let (Some(h), Some(frames)) = (&config.history, &x.history) {
                // A robot's tick: the history frame's token kept from the tick it was current
                // (`lelan_infer::Policy` does this), so only the current frame is encoded.
                let past = frames.clone().narrow(1, 0, 3 * h.context_frames);
                let current = frames.clone().narrow(1, 3 * h.context_frames, 3);
                let kept = policy
                    .frame_tokens_with(
                        Some(&prepared),
                        past.reshape([
                            batch * h.context_frames,
                            3,
                            h.image_size_px,
                            h.image_size_px,
                        ]),
                    )
                    .map(|t| t.reshape([batch, h.context_frames, config.d_model]));
                // Winograd touches only the FiLM network: both share the history encoder.
                // As `lelan_infer::Policy` runs it: the new frame's token beside the FiLM
                // network.
                let tick = |encoders: &lelan_cpu::PreparedEncoders| {
                    let (film, new) = policy.film_features_beside(
                        Some(encoders),
                        x.image.clone(),
                        x.text.clone(),
                        || policy.frame_tokens_with(Some(encoders), current.clone()),
                    );
                    let tokens = kept
                        .clone()
                        .zip(new)
                        .map(|(k, n)| Tensor::cat(vec![k, n.unsqueeze_dim::<3>(1)], 1));
                    finish(policy.forward_from_tokens(film, tokens).v_mps)
                };
                let [full, kept_ms, kept_winograd] = interleaved(
                    &args,
                    &device,
                    [&prepared_forward, &|| tick(&prepared), &|| tick(&winograd)],
                );
                println!(
                    "{:<18} {:<21} {:>7.2} ms/frame (min {:.2}): a robot's tick, the history \
                     frame's token kept; interleaved with the whole forward's {:.2} ms ({:.2}x); \
                     with Winograd {:.2} ms (min {:.2})",
                    "",
                    "prepared, token kept",
                    per_frame(kept_ms.0),
                    per_frame(kept_ms.1),
                    per_frame(full.0),
                    full.0 / kept_ms.0,
                    per_frame(kept_winograd.0),
                    per_frame(kept_winograd.1),
                );
            }
            for (name, (med, min)) in [
                ("modules, conv routes", routes),
                ("modules, stock conv2d", stock),
            ] {
                println!(
                    "{:<18} {name:<21} {:>7.2} ms/frame (min {:.2}), {:>6.1} GFLOP/s ({:.2}x prepared)",
                    "",
                    per_frame(med),
                    per_frame(min),
                    rate(med),
                    med / prep.0,
                );
            }
            if args.stages {
                stages(&policy, &config, batch, &args, &device);
                let flops = forward_flops(&config);
                prepared_stages((&prepared.film, &policy), &x, &flops, (&args, &device));
                if let (Some(h), Some(p), Some(frames)) =
                    (&policy.history, &prepared.history, &x.history)
                {
                    let [modules, ours] = interleaved(
                        &args,
                        &device,
                        [&|| finish(h.forward(frames.clone())), &|| {
                            finish(h.forward_with(frames.clone(), |f| p.forward(f)))
                        }],
                    );
                    println!(
                        "    history branch ({} frames per sample): modules {:.2} ms/frame, prepared {:.2} ms/frame ({:.2}x)",
                        h.frames,
                        modules.0 / batch as f64,
                        ours.0 / batch as f64,
                        modules.0 / ours.0
                    );
                    let mut split: Vec<_> = (0..args.runs)
                        .map(|_| {
                            let mut times = Default::default();
                            h.forward_with(frames.clone(), |f| {
                                let (features, t) = p.forward_profiled(f);
                                times = t;
                                features
                            });
                            times
                        })
                        .collect();
                    split.sort_by(|a, b| a.total_s().total_cmp(&b.total_s()));
                    let t = split[split.len() / 2];
                    println!(
                        "    prepared EfficientNet (median run), per frame: rows {:.2} ms, matmul {:.2} ms, fused passes (depthwise, GroupNorm, swish, SE) {:.2} ms",
                        t.rows_s * 1e3 / batch as f64,
                        t.matmul_s * 1e3 / batch as f64,
                        t.fused_s * 1e3 / batch as f64
                    );
                }
            }
        }
    }
    Ok(())
}

/// One convolution of the network: `(c_in, c_out, kernel, stride, padding, input side)`.
type ConvShape = (usize, usize, usize, usize, usize, usize);

fn layers(args: &BenchArgs) -> anyhow::Result<()> {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    use lelan_model::vision::{conv2d_lowered, route};
    let config = LelanConfig::preset(&args.preset)
        .ok_or_else(|| anyhow::anyhow!("unknown preset `{}`", args.preset))?;
    let film = &config.film;
    let mut shapes: Vec<(String, ConvShape)> = Vec::new();
    let mut side = config.image_size_px;
    let mut c_in = 3;
    for &k in &film.stem_kernels {
        let name = format!("stem {k}x{k} s2 {c_in}->{} @{side}", film.channels);
        shapes.push((name, (c_in, film.channels, k, 2, k / 2, side)));
        side = (side + 2 * (k / 2) - k) / 2 + 1;
        c_in = film.channels;
    }
    let c = film.channels;
    shapes.push((
        format!("res 1x1 {}->{c} @{side}", c + 2),
        (c + 2, c, 1, 1, 0, side),
    ));
    shapes.push((format!("res 3x3 {c}->{c} @{side}"), (c, c, 3, 1, 1, side)));
    for &c_out in &film.deep_channels {
        let name = format!("deep 3x3 s2 {c_in}->{c_out} @{side}");
        shapes.push((name, (c_in, c_out, 3, 2, 1, side)));
        side = (side + 2 - 3) / 2 + 1;
        c_in = c_out;
    }
    println!(
        "{} FiLM convolutions at batch 1, median of {} runs; `gemm` is one [C_out, C_in·k²] × [C_in·k², H_o·W_o] matmul of the same FLOPs",
        config.name, args.runs
    );
    println!(
        "{:<30} {:>7} {:>7} {:>9} {:>9} {:>6} {:>9} {:>6} {:>8} {:>7} {:>7} {:>6}",
        "layer",
        "MMAC",
        "route",
        "stock ms",
        "routes ms",
        "ratio",
        "prep ms",
        "ratio",
        "gemm ms",
        "prep GF",
        "gemm GF",
        "share"
    );
    for backend in &args.backend {
        let device = crate::backend::device(backend)?;
        for (name, (ci, co, k, st, p, side)) in &shapes {
            let conv = Conv2dConfig::new([*ci, *co], [*k, *k])
                .with_stride([*st, *st])
                .with_padding(PaddingConfig2d::Explicit(*p, *p, *p, *p))
                .init(&device);
            let x = Tensor::<4>::random(
                [1, *ci, *side, *side],
                burn::tensor::Distribution::Normal(0.0, 1.0),
                &device,
            );
            let so = (side + 2 * p - k) / st + 1;
            let macs = (co * ci * k * k * so * so) as f64;
            let (stock, _) = median_ms(args.runs, args.warmup, &device, || {
                finish(conv.forward(x.clone()))
            });
            let (ours, _) = median_ms(args.runs, args.warmup, &device, || {
                finish(conv2d_lowered(&conv, x.clone()))
            });
            let prepared = lelan_cpu::PreparedConv::new(&conv)?;
            let chw = x.clone().into_data().try_into_vec_as::<f32>()?;
            let hwc = lelan_cpu::channels_last(&chw, *ci);
            let buffers = lelan_cpu::Scratch::default();
            let (prep, _) = median_ms(args.runs, args.warmup, &device, || {
                let _ = prepared.forward(&hwc, [*side, *side], &buffers);
            });
            let random = |shape: [usize; 2]| {
                Tensor::<2>::random(shape, burn::tensor::Distribution::Normal(0.0, 1.0), &device)
            };
            let (a, b) = (random([*co, ci * k * k]), random([ci * k * k, so * so]));
            let (gemm, _) = median_ms(args.runs, args.warmup, &device, || {
                finish(a.clone().matmul(b.clone()))
            });
            let rate = |ms: f64| 2.0 * macs / (ms * 1e6);
            println!(
                "{name:<30} {:>7.1} {:>7} {stock:>9.3} {ours:>9.3} {:>6.2} {prep:>9.3} {:>6.2} {gemm:>8.3} {:>7.1} {:>7.1} {:>6.2}",
                macs / 1e6,
                format!("{:?}", route(&conv, &x)).to_lowercase(),
                stock / ours,
                stock / prep,
                rate(prep),
                rate(gemm),
                gemm / prep,
            );
            if let Ok(winograd) = lelan_cpu::WinogradConv::new(&conv) {
                let (wino, _) = median_ms(args.runs, args.warmup, &device, || {
                    let _ = winograd.forward(&hwc, [*side, *side], &buffers);
                });
                // Its own products: 16 of [tiles, C_in] × [C_in, C_out] in one batched call.
                let tiles = so.div_ceil(2).pow(2);
                let random3 = |shape: [usize; 3]| {
                    Tensor::<3>::random(
                        shape,
                        burn::tensor::Distribution::Normal(0.0, 1.0),
                        &device,
                    )
                };
                let (v, u) = (random3([16, tiles, *ci]), random3([16, *ci, *co]));
                let (batched, _) = median_ms(args.runs, args.warmup, &device, || {
                    finish(v.clone().matmul(u.clone()))
                });
                let products = (16 * tiles * ci * co) as f64;
                println!(
                    "{:<30} {:>7.1} {:>7} {:>9} {:>9} {:>6} {wino:>9.3} {:>6.2} {batched:>8.3} {:>7.1} {:>7.1} {:>6.2}",
                    "  the same by Winograd (opt-in)",
                    products / 1e6,
                    "F(2,3)",
                    "",
                    "",
                    "",
                    stock / wino,
                    rate(wino),
                    2.0 * products / (batched * 1e6),
                    batched / wino,
                );
            }
        }
    }
    println!(
        "routes: the modules' conv routes (conv2d_lowered); prep: PreparedConv (channels-last rows × weight, no bias; ThinProduct for weights of >= 2^20 values at <= 64 positions, the last three deep convs of official()); ratio = stock / that (above 1: faster than stock); share = gemm / prep (1 = the layer runs at the gemm's own rate on its W × cols shape)"
    );
    println!(
        "Winograd rows: MMAC = its products' multiply-adds, prep GF = the direct convolution's FLOPs over its time (the rate it stands for), gemm = its 16 batched products [tiles, C_in] × [C_in, C_out] alone, at their own GFLOP/s; share = their time / the layer's"
    );
    Ok(())
}
