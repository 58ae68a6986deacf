//! The training step: batch → text features → policy → objectives → AdamW.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData, activation};
use lelan_cpu::{CpuPolicy, TapedGradients};
use lelan_data::batch::{HostBatch, SampleRng, Sampler};
use lelan_model::head::PathModes;
use lelan_model::text::{ClipTextConfig, ClipTextTower, ClipTokenizer, Padding, PromptEncoder};
use lelan_model::weights::WeightError;
use lelan_model::{
    Clearance, GroundingHeadConfig, LelanConfig, LelanPolicy, ObjectiveWeights, PolicyInput,
    SampleLabels, box_target, clearance_objective, collision_objective_masked, grounding_objective,
    integrate, per_sample_objective, pointing, pose_objective, smooth_objective,
};

use crate::geometry::{Geometry, GeometryBin, SampleGeometry, geometry, geometry_bins};
use crate::schedule::learning_rate;

/// What is trained: the policy, and its small text tower in the `tiny()` recipe (`None` in the
/// frozen-CLIP recipe, where prompt features come from CLIP through a per-prompt cache).
#[derive(Module, Debug)]
pub struct TrainModel {
    /// The policy network.
    pub policy: LelanPolicy,
    /// The trainable text tower.
    pub text: Option<ClipTextTower>,
}

/// Settings of a run; defaults are the official configs' where they exist.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainerConfig {
    /// Policy preset name (`tiny` by default).
    pub preset: String,
    /// Samples per step (official 256).
    pub batch_size: usize,
    /// Peak learning rate (official 1e-4).
    pub learning_rate: f64,
    /// AdamW weight decay (official 0.01).
    pub weight_decay: f64,
    /// Warm-up steps.
    pub warmup_steps: usize,
    /// Steps of the whole run (the cosine ends here).
    pub total_steps: usize,
    /// Side of the history frames for `_col` presets, pixels.
    pub history_px: Option<usize>,
    /// A fine-tune of a policy without a history encoder gives it `tiny_col()`'s (an
    /// EfficientNet over the previous frame and the current one at `history_px`, default 64;
    /// its projection starting at zero), so that the policy also sees where things were a
    /// frame before ([`Trainer::with_history`]). Default false.
    pub add_history: bool,
    /// Seed of the sample draws and of the initial weights.
    pub seed: u64,
    /// Weight of J_col (0: pre-training without it; the paper's fine-tuning uses 10).
    pub collision_weight: f64,
    /// Weight of J_clear, the predicted poses' intrusion into the clearance of the labeled
    /// obstacle points ([`lelan_model::clearance_objective`]; labels made with `[teacher]
    /// keep_obstacles`). 0, the default, leaves it out.
    pub clearance_weight: f64,
    /// The clearance J_clear keeps from each obstacle point, metres (the teacher's).
    pub clearance_m: f64,
    /// Metres from the labeled target within which an obstacle point keeps
    /// `clearance_near_target_m` instead of `clearance_m` ([`lelan_model::Clearance`]: a
    /// neighbour or the wall behind it, which an arriving path must come near). 0, the
    /// default, gives every point `clearance_m`. Also read as `clearance_target_free_m`.
    #[serde(alias = "clearance_target_free_m")]
    pub clearance_near_target_radius_m: f64,
    /// The clearance J_clear keeps from the points near the target, metres; 0, the default,
    /// leaves them out.
    pub clearance_near_target_m: f64,
    /// J_clear counts the samples whose target lies farther ahead than this, metres (default
    /// 1, J_col's mask); 0 counts every sample, the last metre to a target too.
    pub clearance_min_target_z_m: f64,
    /// Weight of J_ground, the grounding head's cross-entropy against where the prompted
    /// object's box lies in the image ([`lelan_model::grounding`]); a policy without the head
    /// gets a linear one (ours; the commands do not read it). 0, the default, trains none.
    pub grounding_weight: f64,
    /// Whether the policy's commands read its grounding head (ours,
    /// [`lelan_model::grounding::GroundingHeadConfig::fused`]): a policy without a fused head
    /// gets one whose projection starts at zero. Default false.
    pub grounding_fused: bool,
    /// Paths the velocity head proposes (ours, [`lelan_model::LelanConfig::path_modes`]);
    /// 1, the default, is the official head. A policy with one path gets the others as
    /// copies of its last layer and a selector that starts at zero (the commands unchanged).
    /// Each sample trains the path whose objective is lowest (winner takes all; the others
    /// share [`LOSER_SHARE`] of theirs) and the selector to pick it ([`path_modes_loss`]).
    pub path_modes: usize,
    /// Weight of the selector's cross-entropy against the path that won (default 0.1).
    pub path_select_weight: f64,
    /// Side of the network input, pixels (`None`: the preset's `image_size_px`).
    pub image_px: Option<usize>,
    /// A frozen text encoder's weights: CLIP ViT-B/32 (512-wide features) or the MiniLM
    /// sentence encoder (all-MiniLM-L6-v2's `model.safetensors`, 384-wide; see
    /// `weights/fetch_minilm.sh`). Prompt features come from it (computed once per prompt and
    /// cached) instead of a trainable tower; the policy's `text_dim` must be its width, or, when
    /// fine-tuning a bundle, becomes it (the FiLM generator's weight starts at zero, its bias
    /// kept). `frozen_clip`, the older name, is read too.
    #[serde(alias = "frozen_clip")]
    pub frozen_text: Option<std::path::PathBuf>,
    /// When `frozen_text` replaces a fine-tuned bundle's tower (`lelan train` with `init_from`):
    /// samples whose prompts fit the map from the new features onto the old tower's
    /// ([`Trainer::fit_text_map`], default 8 192); 0 starts the FiLM generator's weight at zero.
    pub frozen_text_fit_draws: usize,
    /// Run the FiLM network's forward and backward on the host
    /// (`lelan_cpu::CpuPolicy::forward_taped`: the same gradients; on a CPU device a step of
    /// `official()` at batch 16 is 2.1–2.5× faster, `tiny()` at batch 32 1.4×) instead of through
    /// the modules' autodiff. Default true; set it false on a GPU device (wgpu), where the
    /// host path would copy every activation to the CPU.
    pub host_film: bool,
    /// Weight of J_text, the mean square gap between the trained text tower's features of
    /// given prompts and fixed target features ([`Trainer::set_text_targets`], a batch of them
    /// per step, by its own backward). `lelan train` gives it the relational prompts ("go to
    /// the fridge near the grey monitor") with the starting tower's feature of the target's
    /// noun alone ("go to the fridge": the prompt is about the fridge, not the monitor) and,
    /// as many, stored prompts with their own starting features (so that what the tower read
    /// in them, colours above all, stays). 0, the default, leaves it out.
    pub text_anchor_weight: f64,
    /// A fine-tune widens the FiLM stem and residual blocks of its starting policy to this
    /// many channels ([`lelan_model::grow`]: the old weights kept, the new channels random,
    /// the weights from them into the old ones zero, so the policy starts as it was). `None`,
    /// the default, or the policy's own width keeps them.
    pub grow_film_channels: Option<usize>,
    /// A fine-tune widens the velocity head's hidden layers to these widths, as
    /// `grow_film_channels` does the FiLM stage. `None`, the default, keeps them.
    pub grow_head_hidden: Option<Vec<usize>>,
}

impl Default for TrainerConfig {
    fn default() -> Self {
        Self {
            preset: "tiny".into(),
            batch_size: 256,
            learning_rate: 1e-4,
            weight_decay: 0.01,
            warmup_steps: 100,
            total_steps: 10_000,
            history_px: None,
            add_history: false,
            seed: 0,
            collision_weight: 0.0,
            clearance_weight: 0.0,
            clearance_m: 0.25,
            clearance_near_target_radius_m: 0.0,
            clearance_near_target_m: 0.0,
            clearance_min_target_z_m: lelan_model::COLLISION_MASK_MAX_Z_M,
            grounding_weight: 0.0,
            grounding_fused: false,
            path_modes: 1,
            path_select_weight: 0.1,
            image_px: None,
            frozen_text: None,
            frozen_text_fit_draws: 8192,
            host_film: true,
            text_anchor_weight: 0.0,
            grow_film_channels: None,
            grow_head_hidden: None,
        }
    }
}

/// Reads every parameter, so that lazily initialised ones take their random values now.
struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// What one step measured.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// The step just taken (0-based).
    pub step: usize,
    /// Learning rate used.
    pub learning_rate: f64,
    /// J_pose of the batch.
    pub pose: f64,
    /// J_smooth of the batch.
    pub smooth: f64,
    /// J_col of the batch (over samples with a teacher farther than 1 m; 0 if none).
    pub collision: f64,
    /// J_clear of the batch (computed also when its weight is 0; 0 without obstacle points).
    pub clearance: f64,
    /// J_ground of the batch (0 for a policy without a grounding head).
    pub grounding: f64,
    /// The selector's cross-entropy against the winning paths (0 with one path).
    pub path_select: f64,
    /// J_text of the step's (prompt, target) pairs (0 when it is not trained on).
    pub text_anchor: f64,
}

/// The share of its objective a path that did not win a sample is trained on (a small pull
/// that keeps every path near the data, so that none is left behind unused).
pub const LOSER_SHARE: f64 = 0.05;

/// The labels [`per_sample_objective`] reads, from a batch.
fn labels_of(batch: &lelan_data::batch::Batch) -> SampleLabels {
    SampleLabels {
        target_m: batch.target_m.clone(),
        teacher: batch.teacher.clone(),
        teacher_valid: batch.teacher_valid.clone(),
        obstacles_m: batch.obstacles_m.clone(),
        obstacles_valid: batch.obstacles_valid.clone(),
    }
}

/// Each path's [`per_sample_objective`], `[batch, modes]`.
fn per_path_objective(
    modes: &PathModes,
    labels: &SampleLabels,
    dt_s: f64,
    weights: ObjectiveWeights,
) -> Tensor<2> {
    let [batch, k, n] = modes.v_mps.dims();
    let v = modes.v_mps.clone().reshape([batch * k, n]);
    let w = modes.w_radps.clone().reshape([batch * k, n]);
    let trajectory = integrate(v.clone(), w.clone(), dt_s);
    per_sample_objective(&trajectory, v, w, &labels.repeated(k), k, weights).reshape([batch, k])
}

/// Per sample the path with the lowest objective in `per_path` `[batch, modes]`, the first of
/// equal ones (copies start equal).
fn best_paths(per_path: &Tensor<2>) -> Result<Vec<usize>, String> {
    let [_, k] = per_path.dims();
    let values = host_values(per_path.clone().into_data())?;
    Ok(values
        .chunks_exact(k)
        .map(|row| (0..k).fold(0, |best, i| if row[i] < row[best] { i } else { best }))
        .collect())
}

/// The winner-takes-all loss of a head with several paths: per sample the lowest of the
/// paths' objectives ([`per_sample_objective`]), [`LOSER_SHARE`] / (paths − 1) of each
/// other's, and the
/// selector's cross-entropy against the winner, weighted by `select_weight`. Returns the loss
/// and the cross-entropy. With one path the loss is that path's
/// `J_pose + J_smooth + w_col · J_col + w_clear · J_clear`.
pub fn path_modes_loss(
    modes: &PathModes,
    labels: &SampleLabels,
    dt_s: f64,
    weights: ObjectiveWeights,
    select_weight: f64,
) -> Result<(Tensor<1>, Tensor<1>), String> {
    let [batch, k, _] = modes.v_mps.dims();
    let per_path = per_path_objective(modes, labels, dt_s, weights);
    let mut mask = vec![0.0f32; batch * k];
    for (b, best) in best_paths(&per_path)?.into_iter().enumerate() {
        mask[b * k + best] = 1.0;
    }
    let device = per_path.device();
    let won = Tensor::<2>::from_data(TensorData::new(mask, [batch, k]), &device);
    let lost = won.clone().neg() + 1.0;
    let paths = (per_path.clone() * won.clone()).sum()
        + (per_path * lost).sum() * (LOSER_SHARE / (k - 1).max(1) as f64);
    let select = (activation::log_softmax(modes.logits.clone(), 1) * won)
        .sum()
        .neg()
        / batch as f64;
    Ok((paths + select.clone() * select_weight, select))
}

/// Held-out metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidationStats {
    /// Mean J_pose over the validation batches.
    pub pose: f64,
    /// Mean J_smooth.
    pub smooth: f64,
    /// Mean J_col (per batch).
    pub collision: f64,
    /// Mean distance between the predicted end point and the target, metres.
    pub final_error_m: f64,
    /// The same distance for the straight full-speed path (end point `horizon · dt_s ·
    /// v_max_mps` ahead): what a policy that ignores image and prompt predicts. A policy whose
    /// `final_error_m` is not below it has learned nothing to steer by.
    pub straight_final_error_m: f64,
    /// Samples evaluated.
    pub samples: usize,
    /// Where the end points and first commands go against the targets ([`geometry`]).
    pub geometry: Geometry,
    /// The same by target distance and bearing.
    pub bins: Vec<GeometryBin>,
    /// `(target bearing, end point bearing)` of every sample, radians, + = right.
    pub bearings: Vec<(f64, f64)>,
    /// For a policy with a grounding head: mean J_ground, and the share of samples whose
    /// largest grounding logit lies on a cell the object's box covers (`pointing`).
    pub pointing: Option<PointingStats>,
    /// For a head with several paths: how its selector chose.
    pub paths: Option<PathStats>,
}

/// How a head with several paths chose on held-out samples ([`ValidationStats::paths`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PathStats {
    /// Held-out samples.
    pub samples: usize,
    /// Samples whose selected path is the one with the lowest objective (the one training
    /// would have kept).
    pub picked_best: usize,
    /// Samples that selected each path.
    pub chosen: Vec<usize>,
}

/// The grounding head on held-out samples ([`ValidationStats::pointing`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointingStats {
    /// Mean J_ground per sample.
    pub objective: f64,
    /// Samples whose largest logit lies on the object's box.
    pub hits: usize,
    /// Samples counted (those whose box has an area).
    pub samples: usize,
    /// What pointing at a cell drawn uniformly would score: the mean share of cells the box
    /// covers.
    pub chance: f64,
}

impl PointingStats {
    /// Share of the samples pointed at.
    pub fn rate(&self) -> f64 {
        self.hits as f64 / self.samples.max(1) as f64
    }
}

/// J_ground of `out` against the boxes of `batch`, when the policy has a grounding head: the
/// objective, and the target distribution it was computed against.
pub(crate) fn grounding_of(
    out: &lelan_model::PolicyOutput,
    target_box: Tensor<2>,
) -> Option<(Tensor<1>, Tensor<2>)> {
    let logits = out.grounding.clone()?;
    let [_, positions] = logits.dims();
    let target = box_target(target_box, lelan_model::grounding::grid_side(positions));
    Some((grounding_objective(logits, target.clone()), target))
}

/// A tensor's values on the host as f64.
fn host_values(data: burn::tensor::TensorData) -> Result<Vec<f64>, String> {
    data.convert::<f64>()
        .try_into_vec::<f64>()
        .map_err(|e| format!("{e:?}"))
}

/// The per-sample geometry of a validation batch ([`SampleGeometry`]); `targets` are the
/// batch's `(x, z)` pairs.
fn sample_geometry(
    out: &lelan_model::PolicyOutput,
    batch: &lelan_data::batch::Batch,
    targets: &[f64],
) -> Result<Vec<SampleGeometry>, String> {
    let [n, horizon] = out.w_radps.dims();
    let end = host_values(out.trajectory.final_position().into_data())?;
    let w = host_values(out.w_radps.clone().into_data())?;
    let [_, steps, _] = batch.teacher.dims();
    let steps = steps.min(horizon);
    // The poses J_col compares with the teacher, in its (forward, left) layout.
    let path = host_values(out.trajectory.robot_forward_left(steps).into_data())?;
    let teacher = host_values(batch.teacher.clone().narrow(1, 0, steps).into_data())?;
    let valid = host_values(batch.teacher_valid.clone().into_data())?;
    // The whole path against the obstacle points of the corridor.
    let whole = host_values(out.trajectory.robot_forward_left(horizon).into_data())?;
    let [_, most, _] = batch.obstacles_m.dims();
    let points = host_values(batch.obstacles_m.clone().into_data())?;
    let present = host_values(batch.obstacles_valid.clone().into_data())?;
    let path_hits = |i: usize| -> Option<bool> {
        let real: Vec<&[f64]> = (0..most)
            .filter(|&k| present[i * most + k] > 0.5)
            .map(|k| &points[(i * most + k) * 2..(i * most + k) * 2 + 2])
            .collect();
        (!real.is_empty()).then(|| {
            whole[i * horizon * 2..(i + 1) * horizon * 2]
                .chunks_exact(2)
                .any(|p| {
                    real.iter().any(|o| {
                        (p[0] - o[0]).hypot(p[1] - o[1]) < crate::geometry::PATH_CLEARANCE_M
                    })
                })
        })
    };
    let spacing = lelan_model::objective::TEACHER_WAYPOINT_SPACING_M;
    let pairs = |values: &[f64], i: usize, scale: f64| -> Vec<[f64; 2]> {
        values[i * steps * 2..(i + 1) * steps * 2]
            .chunks_exact(2)
            .map(|p| [p[0] * scale, p[1] * scale])
            .collect()
    };
    Ok((0..n)
        .map(|i| SampleGeometry {
            target_m: [targets[2 * i], targets[2 * i + 1]],
            end_m: [end[2 * i], end[2 * i + 1]],
            first_w_radps: w[i * horizon],
            teacher: (valid[i] > 0.5).then(|| (pairs(&path, i, 1.0), pairs(&teacher, i, spacing))),
            path_hits: path_hits(i),
        })
        .collect())
}

/// The frozen text encoder `config.frozen_text` names (CLIP ViT-B/32 or MiniLM), its
/// parameters not tracked, so no graph is built for it.
pub(crate) fn frozen_encoder(
    config: &TrainerConfig,
    device: &Device,
) -> Result<PromptEncoder, WeightError> {
    let path = config
        .frozen_text
        .clone()
        .ok_or_else(|| WeightError::BadConfig {
            path: Default::default(),
            reason: "a frozen text encoder needs `frozen_text = \"ViT-B-32.safetensors\"` (or MiniLM's model.safetensors)".into(),
        })?;
    Ok(lelan_model::text::load_prompt_encoder(&path, device)?.no_grad())
}

/// A training run in memory.
pub struct Trainer {
    /// Its settings.
    pub config: TrainerConfig,
    /// The policy config.
    pub policy_config: LelanConfig,
    /// The text tower config.
    pub text_config: ClipTextConfig,
    /// What is trained.
    pub model: TrainModel,
    pub(crate) optimizer: ModuleOptimizer,
    /// Steps taken so far.
    pub step: usize,
    /// The sample generator (saved with checkpoints so a resumed run draws the same batches).
    pub rng: SampleRng,
    pub(crate) tokenizer: ClipTokenizer,
    /// The frozen text encoder with its prompt cache (`frozen_text`).
    pub(crate) frozen: Option<PromptEncoder>,
    /// The autodiff device.
    pub device: Device,
    /// The host FiLM path's row matrices, kept from one step to the next.
    pub(crate) rows: std::sync::Arc<lelan_cpu::Scratch>,
    /// (prompt, target feature) pairs for J_text (`text_anchor_weight`).
    pub(crate) text_targets: Vec<crate::TextTarget>,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("config", &self.config)
            .field("step", &self.step)
            .finish_non_exhaustive()
    }
}

pub(crate) fn optimizer(config: &TrainerConfig) -> ModuleOptimizer {
    path_optimizer(config.host_film, config.weight_decay as f32)
}

/// The optimiser a training step on one path takes: PyTorch's AdamW (betas (0.9, 0.999), eps
/// 1e-8; burn's default eps is 1e-5) with `weight_decay`, through burn's modules, or fused on
/// the host with the host FiLM path (`host_film`: the same bits and state, one pass per
/// parameter, adamw.rs).
pub fn path_optimizer(host_film: bool, weight_decay: f32) -> ModuleOptimizer {
    let epsilon = 1e-8;
    if host_film {
        ModuleOptimizer::from(crate::FusedAdamW::new(epsilon, weight_decay))
    } else {
        AdamWConfig::new()
            .with_epsilon(epsilon)
            .with_weight_decay(weight_decay)
            .init()
    }
}

/// One forward and backward of `policy` on `input`: through burn's modules and autodiff, or
/// (`host_film`) through the host FiLM path's taped forward, whose row matrices come from
/// `rows` (keep one for a whole run). `loss` turns the output into the objective; the
/// gradients are those of `module`'s parameters (the module that holds `policy`, so that a
/// text tower whose features entered `input` gets its share).
pub fn forward_backward<M: Module>(
    policy: &LelanPolicy,
    module: &M,
    input: PolicyInput,
    host_film: bool,
    rows: &std::sync::Arc<lelan_cpu::Scratch>,
    loss: impl FnOnce(&lelan_model::PolicyOutput) -> Tensor<1>,
) -> Result<GradientsParams, Box<dyn std::error::Error + Send + Sync>> {
    if host_film {
        let taped = policy.forward_taped(input, rows)?;
        let loss = loss(&taped.output);
        Ok(gradients_params(taped.backward(policy, loss)?, module))
    } else {
        let loss = loss(&policy.forward(input));
        Ok(GradientsParams::from_grads(loss.backward(), module))
    }
}

/// `policy` ([`Module::valid`]: on the autodiff device's inner backend) on `input`, moved
/// there too: the same values as the autodiff forward, without keeping the activations for a
/// backward that never comes (until the next optimiser step, they add up over an
/// evaluation's batches).
pub(crate) fn forward_without_autodiff(
    policy: &LelanPolicy,
    input: PolicyInput,
) -> lelan_model::PolicyOutput {
    policy.forward(PolicyInput {
        image: input.image.without_autodiff(),
        text: input.text.without_autodiff(),
        history: input.history.map(|h| h.without_autodiff()),
    })
}

/// Why a batch could not be drawn (a sampling or decoding error).
pub type DrawError = Box<dyn std::error::Error + Send + Sync>;

/// What decides a trainer's batches besides the sampler and the generator
/// ([`Trainer::plan`]); it borrows nothing, so another thread can draw with it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchPlan {
    /// Samples per batch.
    pub batch_size: usize,
    /// Side of the history frames, for a policy with a history encoder.
    pub history_px: Option<usize>,
}

impl BatchPlan {
    /// Draws `batch_size` samples with `rng` and decodes them in host memory.
    pub fn draw(&self, sampler: &Sampler<'_>, rng: &mut SampleRng) -> Result<HostBatch, DrawError> {
        let draws = (0..self.batch_size)
            .map(|_| sampler.draw(rng))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(sampler.assemble_host(&draws, self.history_px)?)
    }

    /// Runs `work` with `next`, which returns the batches this plan draws from `sampler`
    /// starting with `rng`, in order, each with the generator after it: the batches and
    /// generators [`Trainer::step`] would draw. They are drawn and decoded on a thread of
    /// their own, one batch ahead, so that the decoding overlaps the step that runs meanwhile.
    pub fn prefetch<R>(
        self,
        sampler: &Sampler<'_>,
        rng: SampleRng,
        work: impl FnOnce(&mut dyn FnMut() -> Result<(HostBatch, SampleRng), DrawError>) -> R,
    ) -> R {
        std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::sync_channel(1);
            scope.spawn(move || {
                let mut rng = rng;
                loop {
                    let drawn = self.draw(sampler, &mut rng).map(|h| (h, rng.clone()));
                    let failed = drawn.is_err();
                    // The receiver is gone once `work` returns: nothing more is wanted.
                    if tx.send(drawn).is_err() || failed {
                        break;
                    }
                }
            });
            let mut next = move || {
                rx.recv()
                    .map_err(|_| DrawError::from("the batch thread stopped"))?
            };
            work(&mut next)
        })
    }
}

impl Trainer {
    /// A fresh run; `device` must be an autodiff device. It seeds the device's generator with
    /// `config.seed`, which the weights and every step's dropout then draw from: a second
    /// trainer working on the same device at the same time (another thread) moves both.
    pub fn new(
        config: TrainerConfig,
        policy_config: LelanConfig,
        text_config: ClipTextConfig,
        device: Device,
    ) -> Self {
        device.seed(config.seed);
        let model = TrainModel {
            policy: policy_config.init(&device),
            text: Some(text_config.init(&device)),
        };
        Self {
            optimizer: optimizer(&config),
            rng: SampleRng(config.seed ^ 0x5eed),
            config,
            policy_config,
            text_config,
            model,
            step: 0,
            tokenizer: ClipTokenizer::openai(),
            frozen: None,
            device,
            rows: Default::default(),
            text_targets: Vec::new(),
        }
        .with_grounding_head()
        .with_path_modes()
    }

    /// Gives a policy without a grounding head a linear one (random weights from the device's
    /// generator) when the run trains it (`grounding_weight` > 0) or fuses it
    /// (`grounding_fused`), and a fused head's projection (zero: the commands unchanged) to a
    /// head without one when the run fuses it; the other weights are left as they are.
    pub fn with_grounding_head(mut self) -> Self {
        let fused = self.config.grounding_fused;
        let wanted = self.config.grounding_weight > 0.0 || fused;
        let d_model = self.policy_config.d_model;
        let channels = self.policy_config.film.channels;
        let config = match (&self.policy_config.grounding, wanted) {
            (None, true) => Some(GroundingHeadConfig::new(
                channels,
                Vec::new(),
                fused,
                d_model,
            )),
            (Some(g), _) if fused && !g.fused => Some(GroundingHeadConfig {
                fused: true,
                ..g.clone()
            }),
            _ => None,
        };
        if let Some(config) = config {
            // Parameters take their random values when first read: read every one now, so
            // that the head's draws come after them and leave them as without a head.
            self.model.visit(&mut Materialise);
            let fresh = config.init(&self.device);
            let head = match self.model.policy.grounding.take() {
                Some(old) => lelan_model::GroundingHead {
                    fusion: fresh.fusion,
                    ..old
                },
                None => fresh,
            };
            self.model.policy.grounding = Some(head);
            self.policy_config.grounding = Some(config);
        }
        self
    }

    /// Widens the policy as the run asks ([`TrainerConfig::grow_film_channels`],
    /// [`TrainerConfig::grow_head_hidden`]); a policy already that wide is left as it is (a
    /// resumed run). The message says what growth the policy cannot take.
    pub fn with_growth(mut self) -> Result<Self, String> {
        let config = &self.policy_config;
        let growth = lelan_model::Growth {
            film_channels: self
                .config
                .grow_film_channels
                .filter(|&c| c != config.film.channels),
            head_hidden: self
                .config
                .grow_head_hidden
                .clone()
                .filter(|h| *h != config.head_hidden),
        };
        if growth.is_none() {
            return Ok(self);
        }
        self.model.visit(&mut Materialise);
        let placeholder = self.policy_config.init(&self.device);
        let policy = std::mem::replace(&mut self.model.policy, placeholder);
        let (grown, grown_config) =
            lelan_model::grow(policy, &self.policy_config, &growth, &self.device)?;
        self.model.policy = grown;
        self.policy_config = grown_config;
        Ok(self)
    }

    /// Gives a policy without a history encoder the one of `tiny_col()` when the run asks for
    /// it ([`TrainerConfig::add_history`]): the encoder random, its projection zero, so the
    /// history tokens start as their positions alone. A policy with one is left as it is.
    pub fn with_history(mut self) -> Self {
        if !self.config.add_history || self.model.policy.history.is_some() {
            return self;
        }
        let mut history = LelanConfig::tiny_col()
            .history
            .expect("tiny_col() has a history encoder");
        history.image_size_px = self.config.history_px.unwrap_or(history.image_size_px);
        self.model.visit(&mut Materialise);
        let mut encoder = history.init(self.policy_config.d_model, &self.device);
        encoder.projection.weight =
            Param::from_tensor(encoder.projection.weight.val().zeros_like());
        if let Some(bias) = &mut encoder.projection.bias {
            *bias = Param::from_tensor(bias.val().zeros_like());
        }
        self.model.policy.history = Some(encoder);
        self.policy_config.history = Some(history);
        self
    }

    /// Puts the run's frozen text encoder ([`TrainerConfig::frozen_text`]) in place of the
    /// trainable tower of a fine-tuned bundle. When its width differs from the policy's
    /// `text_dim`, the FiLM generator gets a zero weight of the new width and keeps its bias:
    /// the policy starts with the FiLM parameters its old tower gave on average, the same for
    /// every prompt, and learns to read the new features. A run without one is left as it is.
    pub fn with_frozen_text(mut self) -> Result<Self, WeightError> {
        if self.config.frozen_text.is_none() {
            return Ok(self);
        }
        let encoder = frozen_encoder(&self.config, &self.device)?;
        let dim = encoder.dim();
        if dim != self.policy_config.text_dim {
            self.model.visit(&mut Materialise);
            let generator = &mut self.model.policy.film.generator;
            let [_, out] = generator.weight.val().dims();
            generator.weight = Param::from_tensor(Tensor::zeros([dim, out], &self.device));
            self.policy_config.text_dim = dim;
            self.policy_config.film.text_dim = dim;
        }
        self.model.text = None;
        self.frozen = Some(encoder);
        Ok(self)
    }

    /// Gives a policy with one path the run's [`TrainerConfig::path_modes`]: the other paths'
    /// last layers copies of its own, the selector zero (so the commands are unchanged until a
    /// step). A policy that has paths already, or a run with one, is left as it is.
    pub fn with_path_modes(mut self) -> Self {
        let k = self.config.path_modes;
        if k < 2 || self.model.policy.head.selector.is_some() {
            return self;
        }
        self.model.visit(&mut Materialise);
        let head = &mut self.model.policy.head;
        let last = head.layers.last().expect("the head has layers").clone();
        let copy = |p: &Param<Tensor<2>>| Param::from_tensor(p.val());
        head.modes = (1..k)
            .map(|_| burn::nn::Linear {
                weight: copy(&last.weight),
                bias: last.bias.as_ref().map(|b| Param::from_tensor(b.val())),
            })
            .collect();
        head.selector = Some(lelan_model::head::zero_selector(
            self.policy_config.d_model,
            k,
            &self.device,
        ));
        self.policy_config.path_modes = Some(k);
        self
    }

    /// A fresh run with a frozen text encoder: `config.frozen_text` names CLIP ViT-B/32 or
    /// MiniLM weights; only the policy is trained.
    pub fn new_frozen_text(
        config: TrainerConfig,
        policy_config: LelanConfig,
        device: Device,
    ) -> Result<Self, WeightError> {
        let encoder = frozen_encoder(&config, &device)?;
        let path = config.frozen_text.clone().unwrap_or_default();
        if policy_config.text_dim != encoder.dim() {
            return Err(WeightError::BadConfig {
                path,
                reason: format!(
                    "preset {} takes {}-wide prompt features, the {}",
                    policy_config.name,
                    policy_config.text_dim,
                    encoder.describe()
                ),
            });
        }
        let mut t = Self::new(
            config,
            policy_config,
            ClipTextConfig::vit_b32(),
            device.clone(),
        );
        t.model.text = None;
        t.frozen = Some(encoder);
        Ok(t)
    }

    /// Prompt features `[prompts, text_dim]`: the trainable tower's, or the frozen encoder's
    /// from its per-prompt cache (no gradient flows into it).
    pub fn text_features(
        &self,
        prompts: &[String],
    ) -> Result<burn::tensor::Tensor<2>, Box<dyn std::error::Error + Send + Sync>> {
        match (&self.frozen, &self.model.text) {
            (Some(encoder), _) => {
                let features = prompts
                    .iter()
                    .map(|p| encoder.encode(p).map(|e| e.feature))
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(burn::tensor::Tensor::cat(features, 0).detach())
            }
            (None, Some(tower)) => {
                let tokens: Vec<_> = prompts.iter().map(|p| self.tokenizer.tokenize(p)).collect();
                Ok(tower.forward(&tokens, Padding::RealLength, &self.device))
            }
            (None, None) => Err("no text tower and no frozen text encoder".into()),
        }
    }

    /// What decides this trainer's batches besides the sampler and the generator.
    pub fn plan(&self) -> BatchPlan {
        BatchPlan {
            batch_size: self.config.batch_size,
            history_px: self
                .policy_config
                .history
                .as_ref()
                .map(|h| self.config.history_px.unwrap_or(h.image_size_px)),
        }
    }

    /// Draws a batch of `batch_size` samples with `rng` and runs the text tower on it: the
    /// policy's input and the targets.
    fn draw_batch(
        &self,
        sampler: &Sampler<'_>,
        rng: &mut SampleRng,
    ) -> Result<(PolicyInput, lelan_data::batch::Batch), Box<dyn std::error::Error + Send + Sync>>
    {
        let host = self.plan().draw(sampler, rng)?;
        self.input_from(host.to_device(&self.device))
    }

    /// Decodes `draws` (history frames at the run's side, when the policy has a history
    /// encoder) and runs the text tower on their prompts: the policy's input and the batch.
    pub(crate) fn input_of(
        &self,
        sampler: &Sampler<'_>,
        draws: &[lelan_data::batch::Draw],
    ) -> Result<(PolicyInput, lelan_data::batch::Batch), Box<dyn std::error::Error + Send + Sync>>
    {
        let batch = sampler.assemble(draws, self.plan().history_px, &self.device)?;
        self.input_from(batch)
    }

    /// The text tower on `batch`'s prompts: the policy's input, and the batch.
    fn input_from(
        &self,
        batch: lelan_data::batch::Batch,
    ) -> Result<(PolicyInput, lelan_data::batch::Batch), Box<dyn std::error::Error + Send + Sync>>
    {
        let text = self.text_features(&batch.prompts)?;
        let input = PolicyInput {
            image: batch.image.clone(),
            text,
            history: batch.history.clone(),
        };
        Ok((input, batch))
    }

    /// Evaluates `batches` batches drawn from `sampler` with a generator seeded by `seed`
    /// (the same held-out samples every time), without touching the weights.
    pub fn validate(
        &self,
        sampler: &Sampler<'_>,
        batches: usize,
        seed: u64,
    ) -> Result<ValidationStats, Box<dyn std::error::Error + Send + Sync>> {
        let mut rng = SampleRng(seed);
        let policy = self.model.policy.valid();
        let (mut pose, mut smooth, mut samples) = (0.0, 0.0, 0usize);
        let (mut collision, mut straight) = (0.0, 0.0);
        let mut per_sample = Vec::new();
        // Sums over samples, divided at the end.
        let mut ground: Option<PointingStats> = None;
        let mut paths: Option<PathStats> = None;
        let (dt_s, weights) = (self.policy_config.dt_s, self.objective_weights());
        let reach_m = self.policy_config.horizon as f64
            * self.policy_config.dt_s
            * self.policy_config.v_max_mps;
        for _ in 0..batches {
            let (input, batch) = self.draw_batch(sampler, &mut rng)?;
            let out = forward_without_autodiff(&policy, input);
            if let Some((j, target)) = grounding_of(&out, batch.target_box.clone()) {
                let logits = out.grounding.clone().ok_or("grounding logits")?;
                let [rows, cells] = target.dims();
                let covered = target.clone().greater_elem(0.0).float().sum();
                let g = ground.get_or_insert_default();
                g.chance += covered.into_scalar::<f64>() / cells as f64;
                g.objective += j.into_scalar::<f64>() * rows as f64;
                for hit in pointing(logits, target).into_iter().flatten() {
                    g.hits += usize::from(hit);
                    g.samples += 1;
                }
            }
            if let Some(modes) = &out.modes {
                let per_path = per_path_objective(modes, &labels_of(&batch), dt_s, weights);
                let chosen = host_values(modes.logits.clone().argmax(1).float().into_data())?;
                let p = paths.get_or_insert_with(|| PathStats {
                    chosen: vec![0; modes.logits.dims()[1]],
                    ..PathStats::default()
                });
                for (best, chose) in best_paths(&per_path)?.into_iter().zip(chosen) {
                    let chose = chose as usize;
                    p.samples += 1;
                    p.picked_best += usize::from(chose == best);
                    p.chosen[chose] += 1;
                }
            }
            let targets = host_values(batch.target_m.clone().into_data())?;
            straight += targets
                .chunks_exact(2)
                .map(|t| t[0].hypot(t[1] - reach_m))
                .sum::<f64>();
            per_sample.extend(sample_geometry(&out, &batch, &targets)?);
            let target = batch.target_m.clone();
            collision += collision_objective_masked(
                &out.trajectory,
                batch.target_m,
                batch.teacher,
                batch.teacher_valid,
            )
            .into_scalar::<f64>();
            let n = self.config.batch_size;
            pose += pose_objective(&out.trajectory, target).into_scalar::<f64>() * n as f64;
            smooth += smooth_objective(out.v_mps, out.w_radps).into_scalar::<f64>() * n as f64;
            samples += n;
        }
        let n = samples.max(1) as f64;
        let geometry = geometry(&per_sample);
        Ok(ValidationStats {
            pose: pose / n,
            smooth: smooth / n,
            collision: collision / batches.max(1) as f64,
            final_error_m: geometry.end_error_m,
            straight_final_error_m: straight / n,
            samples,
            geometry,
            bins: geometry_bins(&per_sample),
            bearings: per_sample
                .iter()
                .map(|s| (s.bearing_rad(), s.end_m[0].atan2(s.end_m[1])))
                .collect(),
            pointing: ground.map(|g| PointingStats {
                objective: g.objective / n,
                chance: g.chance / n,
                ..g
            }),
            paths,
        })
    }

    /// The weights of J_col and J_clear this run trains with.
    fn objective_weights(&self) -> ObjectiveWeights {
        ObjectiveWeights {
            collision: self.config.collision_weight,
            clearance: self.config.clearance_weight,
            clearance_kept: Clearance {
                clearance_m: self.config.clearance_m,
                near_target_radius_m: self.config.clearance_near_target_radius_m,
                near_target_m: self.config.clearance_near_target_m,
                min_target_z_m: self.config.clearance_min_target_z_m,
            },
        }
    }

    /// The (prompt, target feature) pairs J_text is computed on, `batch_size` of them per step
    /// in turn (from pair `step × batch_size`, wrapping); each feature is `text_dim` wide.
    /// Set them again after a resume (they are not in the checkpoint). Errs on a target of
    /// another width or a non-finite one.
    pub fn set_text_targets(
        &mut self,
        targets: Vec<crate::TextTarget>,
    ) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let dim = self.policy_config.text_dim;
        if let Some((prompt, t)) = targets
            .iter()
            .find(|(_, t)| t.len() != dim || t.iter().any(|v| !v.is_finite()))
        {
            return Err(format!(
                "J_text target of {prompt:?}: {} values (finite: {}), the text feature is {dim} wide",
                t.len(),
                t.iter().all(|v| v.is_finite())
            )
            .into());
        }
        self.text_targets = targets;
        Ok(())
    }

    /// J_text of this step's pairs with its graph into the text tower: the mean square gap
    /// between the tower's feature of each prompt and its target. `None` when it is not
    /// trained on (weight 0, no pairs, or no trainable tower).
    fn text_anchor_objective(&self) -> Option<Tensor<1>> {
        let tower = self.model.text.as_ref()?;
        if self.config.text_anchor_weight <= 0.0 || self.text_targets.is_empty() {
            return None;
        }
        let n = self.config.batch_size.min(self.text_targets.len());
        let first = self.step * self.config.batch_size;
        let pairs: Vec<&crate::TextTarget> = (0..n)
            .map(|k| &self.text_targets[(first + k) % self.text_targets.len()])
            .collect();
        let tokens: Vec<_> = pairs
            .iter()
            .map(|(p, _)| self.tokenizer.tokenize(p))
            .collect();
        let features = tower.forward(&tokens, Padding::RealLength, &self.device);
        let dim = self.policy_config.text_dim;
        let targets: Vec<f32> = pairs.iter().flat_map(|(_, t)| t.iter().copied()).collect();
        let targets = Tensor::from_data(TensorData::new(targets, [n, dim]), &self.device);
        Some((features - targets).powi_scalar(2).mean())
    }

    /// One optimiser step on a batch drawn from `sampler`.
    pub fn step(
        &mut self,
        sampler: &Sampler<'_>,
    ) -> Result<StepStats, Box<dyn std::error::Error + Send + Sync>> {
        let mut rng = self.rng.clone();
        let host = self.plan().draw(sampler, &mut rng)?;
        self.step_on(host, rng)
    }

    /// One optimiser step on `host`, the batch [`Trainer::plan`] draws from the sampler with
    /// `rng`; `rng_after` is that generator after the draw. The same step
    /// as [`Trainer::step`], with the drawing done elsewhere (another thread, ahead of time).
    pub fn step_on(
        &mut self,
        host: HostBatch,
        rng_after: SampleRng,
    ) -> Result<StepStats, Box<dyn std::error::Error + Send + Sync>> {
        let rng = rng_after;
        let (input, batch) = self.input_from(host.to_device(&self.device))?;
        let mut parts = None;
        let grounding_weight = self.config.grounding_weight;
        let (dt_s, select_weight) = (self.policy_config.dt_s, self.config.path_select_weight);
        let weights = self.objective_weights();
        let mut failed = None;
        let grads = forward_backward(
            &self.model.policy,
            &self.model,
            input,
            self.config.host_film,
            &self.rows,
            |out| {
                let pose = pose_objective(&out.trajectory, batch.target_m.clone());
                let collision = collision_objective_masked(
                    &out.trajectory,
                    batch.target_m.clone(),
                    batch.teacher.clone(),
                    batch.teacher_valid.clone(),
                );
                let smooth = smooth_objective(out.v_mps.clone(), out.w_radps.clone());
                // Logged also when it is not trained on (weight 0).
                let clear = clearance_objective(
                    &out.trajectory,
                    batch.target_m.clone(),
                    batch.obstacles_m.clone(),
                    batch.obstacles_valid.clone(),
                    weights.clearance_kept,
                );
                let mut select = None;
                let mut loss = match &out.modes {
                    Some(modes) => {
                        let labels = labels_of(&batch);
                        match path_modes_loss(modes, &labels, dt_s, weights, select_weight) {
                            Ok((loss, ce)) => {
                                select = Some(ce);
                                loss
                            }
                            Err(e) => {
                                failed = Some(e);
                                pose.clone()
                            }
                        }
                    }
                    None => {
                        let mut loss = pose.clone() + smooth.clone();
                        if weights.collision > 0.0 {
                            loss = loss + collision.clone() * weights.collision;
                        }
                        if weights.clearance > 0.0 {
                            loss = loss + clear.clone() * weights.clearance;
                        }
                        loss
                    }
                };
                let ground = grounding_of(out, batch.target_box).map(|(j, _)| j);
                if let Some(j) = &ground
                    && grounding_weight > 0.0
                {
                    loss = loss + j.clone() * grounding_weight;
                }
                parts = Some((pose, smooth, collision, clear, ground, select));
                loss
            },
        )?;
        if let Some(e) = failed {
            return Err(format!("the paths' loss: {e}").into());
        }
        self.rng = rng;
        let mut grads = grads;
        let text_anchor = self.text_anchor_objective();
        if let Some(j) = &text_anchor {
            let mut more = GradientsParams::from_grads(
                (j.clone() * self.config.text_anchor_weight).backward(),
                &self.model,
            );
            self.model.visit(&mut MoveInto {
                from: &mut more,
                into: &mut grads,
            });
        }
        let (pose, smooth, collision, clear, ground, select) =
            parts.ok_or("the loss was not computed")?;
        let lr = learning_rate(
            self.step,
            self.config.learning_rate,
            self.config.warmup_steps,
            self.config.total_steps,
        );
        // A module clone shares its tensors; the step returns the updated module.
        self.model = self.optimizer.step(lr, self.model.clone(), grads);
        let stats = StepStats {
            step: self.step,
            learning_rate: lr,
            pose: pose.into_scalar::<f64>(),
            smooth: smooth.into_scalar::<f64>(),
            collision: collision.into_scalar::<f64>(),
            clearance: clear.into_scalar::<f64>(),
            grounding: ground.map_or(0.0, |j| j.into_scalar::<f64>()),
            path_select: select.map_or(0.0, |j| j.into_scalar::<f64>()),
            text_anchor: text_anchor.map_or(0.0, |j| j.into_scalar::<f64>()),
        };
        self.step += 1;
        Ok(stats)
    }
}

/// The [`GradientsParams`] of `module` (which holds the policy that ran the taped forward)
/// from the three parts of a taped backward; a parameter in more than one part (none in the
/// network as built) gets the sum.
pub fn gradients_params<M: Module>(grads: TapedGradients, module: &M) -> GradientsParams {
    let mut params = GradientsParams::from_grads(grads.after_film, module);
    for (id, g) in grads.film.weights {
        add(&mut params, id, g);
    }
    for (id, g) in grads.film.vectors {
        add(&mut params, id, g);
    }
    if let Some(before) = grads.before_film {
        let mut before = GradientsParams::from_grads(before, module);
        module.visit(&mut MoveInto {
            from: &mut before,
            into: &mut params,
        });
    }
    params
}

fn add<const D: usize>(params: &mut GradientsParams, id: ParamId, g: Tensor<D>) {
    let g = match params.remove::<D>(id) {
        Some(old) => old + g,
        None => g,
    };
    params.register(id, g);
}

/// Moves every gradient of `from` into `into`, adding where both hold one.
struct MoveInto<'a> {
    from: &'a mut GradientsParams,
    into: &'a mut GradientsParams,
}

impl ModuleVisitor for MoveInto<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.from.remove::<D>(param.id) {
            add(self.into, param.id, g);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;
    use lelan_data::batch::Batch;
    use lelan_model::{PolicyOutput, collision_objective_masked, integrate};

    #[test]
    fn sample_geometry_reads_the_poses_j_col_compares_and_the_end_j_pose_compares() {
        // Two samples of 24 constant commands; sample 0's teacher is its own first 8 poses
        // (in teacher units), sample 1's the same moved 0.3 m left. J_col, the reference for
        // the layout, is 0 for the first alone; the geometry must say the same: sample 0
        // follows its teacher, sample 1 not, and the pairs differ by exactly 0.3 m.
        let device = Device::flex();
        let (n, horizon, steps) = (2, 24, 8);
        let v = Tensor::<2>::from_data(
            TensorData::new(vec![0.4f32; n * horizon], [n, horizon]),
            &device,
        );
        let w: Vec<f32> = (0..n * horizon)
            .map(|k| if k < horizon { 0.3 } else { -0.2 })
            .collect();
        let w = Tensor::<2>::from_data(TensorData::new(w, [n, horizon]), &device);
        let trajectory = integrate(v.clone(), w.clone(), 0.333);
        let spacing = lelan_model::objective::TEACHER_WAYPOINT_SPACING_M as f32;
        let own = trajectory
            .robot_forward_left(steps)
            .into_data()
            .try_to_vec::<f32>()
            .expect("poses");
        let teacher: Vec<f32> = own
            .chunks_exact(2)
            .enumerate()
            .flat_map(|(k, p)| {
                let left = if k >= steps { 0.3 } else { 0.0 };
                [p[0] / spacing, (p[1] + left) / spacing]
            })
            .collect();
        let teacher = Tensor::<3>::from_data(TensorData::new(teacher, [n, steps, 2]), &device);
        let target_m = Tensor::<2>::from_data(
            TensorData::new(vec![-1.0f32, 3.0, 1.0, 3.0], [n, 2]),
            &device,
        );
        let one = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 0.0], [n]), &device);
        let only_first =
            collision_objective_masked(&trajectory, target_m.clone(), teacher.clone(), one)
                .into_scalar::<f64>();
        assert!(only_first < 1e-10, "J_col of the first sample {only_first}");
        let out = PolicyOutput {
            film_features: Tensor::zeros([n, 1], &device),
            embedding: Tensor::zeros([n, 1], &device),
            v_mps: v,
            w_radps: w,
            trajectory: trajectory.clone(),
            grounding: None,
            modes: None,
        };
        let batch = Batch {
            image: Tensor::zeros([n, 3, 1, 1], &device),
            history: None,
            target_m,
            prompts: vec![String::new(); n],
            teacher,
            teacher_valid: Tensor::ones([n], &device),
            obstacles_m: Tensor::zeros([n, 1, 2], &device),
            obstacles_valid: Tensor::zeros([n, 1], &device),
            target_box: Tensor::zeros([n, 4], &device),
        };
        let g = sample_geometry(&out, &batch, &[-1.0, 3.0, 1.0, 3.0]).expect("geometry");
        let end = trajectory
            .final_position()
            .into_data()
            .try_to_vec::<f32>()
            .expect("end");
        for (i, s) in g.iter().enumerate() {
            assert!((s.end_m[0] - end[2 * i] as f64).abs() < 1e-12);
            assert!((s.end_m[1] - end[2 * i + 1] as f64).abs() < 1e-12);
            let (path, taught) = s.teacher.as_ref().expect("teacher");
            assert_eq!((path.len(), taught.len()), (steps, steps));
            let shift = if i == 0 { 0.0 } else { 0.3 };
            for (p, t) in path.iter().zip(taught) {
                assert!((t[0] - p[0]).abs() < 1e-5 && (t[1] - p[1] - shift).abs() < 1e-5);
            }
        }
        assert!((g[0].first_w_radps - 0.3).abs() < 1e-6 && (g[1].first_w_radps + 0.2).abs() < 1e-6);
        let summary = crate::geometry::geometry(&g);
        assert_eq!(summary.with_teacher, 2);
        assert!((summary.teacher_followed - 0.5).abs() < 1e-12);
    }

    #[test]
    fn path_modes_loss_keeps_each_samples_best_path_and_scores_the_selector_against_it() {
        let device = Device::flex();
        let (batch, k, n, steps, points) = (2, 2, 24, 8, 2);
        // Path 0 straight at 0.3 m/s, path 1 turning left; sample 0's target straight ahead
        // (path 0 wins), sample 1's ahead on the left (path 1 wins).
        let mut v = Vec::new();
        let mut w = Vec::new();
        for _ in 0..batch {
            for path in 0..k {
                v.extend(std::iter::repeat_n(0.3f32, n));
                w.extend(std::iter::repeat_n(
                    if path == 0 { 0.0f32 } else { 0.15 },
                    n,
                ));
            }
        }
        let t3 = |v: Vec<f32>, shape: [usize; 3]| {
            Tensor::<3>::from_data(TensorData::new(v, shape), &device)
        };
        let t2 = |v: Vec<f32>, shape: [usize; 2]| {
            Tensor::<2>::from_data(TensorData::new(v, shape), &device)
        };
        let modes = PathModes {
            v_mps: t3(v, [batch, k, n]),
            w_radps: t3(w, [batch, k, n]),
            logits: t2(vec![0.5, -0.5, 1.0, 1.0], [batch, k]),
        };
        let labels = SampleLabels {
            target_m: t2(vec![0.0, 2.4, -1.2, 1.9], [batch, 2]),
            teacher: Tensor::zeros([batch, steps, 2], &device),
            teacher_valid: Tensor::zeros([batch], &device),
            obstacles_m: t3(
                vec![1.0, 0.2, 1.5, -0.1, 1.0, 0.4, 0.8, 0.6],
                [batch, points, 2],
            ),
            obstacles_valid: Tensor::ones([batch, points], &device),
        };
        let weights = ObjectiveWeights {
            collision: 20.0,
            clearance: 50.0,
            clearance_kept: 0.4.into(),
        };
        // Each path on its own, as a one-path batch.
        let alone = |path: usize| -> Vec<f64> {
            let v = modes.v_mps.clone().narrow(1, path, 1).reshape([batch, n]);
            let w = modes.w_radps.clone().narrow(1, path, 1).reshape([batch, n]);
            let trajectory = integrate(v.clone(), w.clone(), 0.333);
            host_values(per_sample_objective(&trajectory, v, w, &labels, 1, weights).into_data())
                .expect("f32")
        };
        let (first, second) = (alone(0), alone(1));
        assert!(
            first[0] < second[0] && second[1] < first[1],
            "{first:?} {second:?}"
        );
        let log_softmax = |a: f64, b: f64| a - (a.exp() + b.exp()).ln();
        let select = -(log_softmax(0.5, -0.5) + log_softmax(1.0, 1.0)) / 2.0;
        let expected = first[0] + second[1] + LOSER_SHARE * (second[0] + first[1]) + 0.3 * select;
        let (loss, ce) = path_modes_loss(&modes, &labels, 0.333, weights, 0.3).expect("loss");
        let (loss, ce) = (loss.into_scalar::<f64>(), ce.into_scalar::<f64>());
        assert!((ce - select).abs() < 1e-6, "selector {ce} against {select}");
        assert!(
            (loss - expected).abs() < 1e-5 * expected,
            "loss {loss} against {expected}"
        );
    }
}
