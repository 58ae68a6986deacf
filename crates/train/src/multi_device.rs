//! Data-parallel training on several devices through burn's own `Learner` (burn-train's
//! `ExecutionStrategy::MultiDevice`, the path burn documents for several GPUs): every device
//! runs forward and backward on its own batches, the gradients are summed on the first device,
//! and one AdamW step is taken there.
//!
//! What this path does not have that [`crate::Trainer`] has: exact resume, the metrics CSV and
//! loss plot, a frozen text encoder (the trainable text tower of `tiny()` only), and the warm-up + cosine
//! schedule (a constant learning rate). It is for scaling a run out, not for the default
//! recipe.

use std::sync::Arc;

use burn::data::dataloader::{DataLoader, DataLoaderIterator, Progress};
use burn::data::dataset::DatasetError;
use burn::module::Module;
use burn::tensor::{Device, Tensor};
use burn::train::metric::LossMetric;
use burn::train::{
    ExecutionStrategy, InferenceStep, Learner, LearningResult, MultiDeviceOptim, RegressionOutput,
    SupervisedTraining, TrainOutput, TrainStep, TrainingStrategy,
};
use lelan_data::batch::{Batch, SampleRng, Sampler, SamplerConfig};
use lelan_data::format::official::Frame;
use lelan_model::text::{ClipTextTower, ClipTokenizer, Padding, Tokens};
use lelan_model::{
    LelanPolicy, PolicyInput, collision_objective_masked, pose_objective, smooth_objective,
};

use crate::TrainerConfig;
use crate::trainer::optimizer;

/// The policy and its trainable text tower, as burn's `Learner` trains them.
#[derive(Module, Debug)]
pub struct LearnerNet {
    /// The policy.
    pub policy: LelanPolicy,
    /// The text tower (trained with it).
    pub text: ClipTextTower,
    /// Weight of J_col in the loss (0 = pre-training).
    pub collision_weight: f64,
}

/// A batch with its prompts tokenized, ready for [`LearnerNet`].
#[derive(Debug, Clone)]
pub struct TokenBatch {
    /// Images, targets and teachers.
    pub batch: Batch,
    /// One token list per sample.
    pub tokens: Vec<Tokens>,
}

impl LearnerNet {
    /// J_pose + J_smooth (+ weight · J_col) of `input`, with the final position `[batch, 2]`.
    pub fn loss(&self, input: TokenBatch) -> (Tensor<1>, Tensor<2>, Tensor<2>) {
        let device = input.batch.image.device();
        let text = self
            .text
            .forward(&input.tokens, Padding::RealLength, &device);
        let b = input.batch;
        let out = self.policy.forward(PolicyInput {
            image: b.image,
            text,
            history: b.history,
        });
        let mut loss = pose_objective(&out.trajectory, b.target_m.clone())
            + smooth_objective(out.v_mps, out.w_radps);
        if self.collision_weight > 0.0 {
            loss = loss
                + collision_objective_masked(
                    &out.trajectory,
                    b.target_m.clone(),
                    b.teacher,
                    b.teacher_valid,
                ) * self.collision_weight;
        }
        (loss, out.trajectory.final_position(), b.target_m)
    }
}

impl TrainStep for LearnerNet {
    type Input = TokenBatch;
    type Output = RegressionOutput;

    fn step(&self, input: TokenBatch) -> TrainOutput<RegressionOutput> {
        let (loss, output, targets) = self.loss(input);
        let grads = loss.backward();
        TrainOutput::new(self, grads, RegressionOutput::new(loss, output, targets))
    }
}

impl InferenceStep for LearnerNet {
    type Input = TokenBatch;
    type Output = RegressionOutput;

    fn step(&self, input: TokenBatch) -> RegressionOutput {
        let (loss, output, targets) = self.loss(input);
        RegressionOutput::new(loss, output, targets)
    }
}

/// Batches drawn from frames the loader owns: batch `i` of an epoch is drawn with the
/// generator seeded by `(seed, i)`, so each device's slice of the epoch is fixed and every run
/// draws the same batches.
#[derive(Debug, Clone)]
pub struct SampledLoader {
    frames: Arc<Vec<Frame>>,
    weights: Option<Arc<Vec<f64>>>,
    config: SamplerConfig,
    tokenizer: Arc<ClipTokenizer>,
    batch_size: usize,
    /// The batch indices `[first, end)` this loader yields.
    first: usize,
    end: usize,
    seed: u64,
    history_px: Option<usize>,
    device: Device,
}

impl SampledLoader {
    /// `batches` batches of `batch_size` samples per epoch from `frames` (uniform over frames,
    /// or by `weights`, one per frame), made on `device`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        frames: Arc<Vec<Frame>>,
        weights: Option<Arc<Vec<f64>>>,
        config: SamplerConfig,
        batch_size: usize,
        batches: usize,
        seed: u64,
        history_px: Option<usize>,
        device: Device,
    ) -> Self {
        Self {
            frames,
            weights,
            config,
            tokenizer: Arc::new(ClipTokenizer::openai()),
            batch_size,
            first: 0,
            end: batches,
            seed,
            history_px,
            device,
        }
    }

    /// Batch `index` of the epoch.
    pub fn batch(&self, index: usize) -> Result<TokenBatch, DatasetError> {
        let refs: Vec<&Frame> = self.frames.iter().collect();
        let sampler = match &self.weights {
            Some(w) => {
                Sampler::weighted(refs, w, self.config.clone()).map_err(DatasetError::new)?
            }
            None => Sampler::new(refs, self.config.clone()),
        };
        let mut rng = SampleRng(self.seed ^ (index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let draws = (0..self.batch_size)
            .map(|_| sampler.draw(&mut rng))
            .collect::<Result<Vec<_>, _>>()
            .map_err(DatasetError::new)?;
        let batch = sampler
            .assemble(&draws, self.history_px, &self.device)
            .map_err(DatasetError::new)?;
        let tokens = batch
            .prompts
            .iter()
            .map(|p| self.tokenizer.tokenize(p))
            .collect();
        Ok(TokenBatch { batch, tokens })
    }
}

struct SampledIter<'a> {
    loader: &'a SampledLoader,
    next: usize,
}

impl Iterator for SampledIter<'_> {
    type Item = Result<TokenBatch, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        (self.next < self.loader.end).then(|| {
            self.next += 1;
            self.loader.batch(self.next - 1)
        })
    }
}

impl DataLoaderIterator<TokenBatch> for SampledIter<'_> {
    fn progress(&self) -> Progress {
        let done = (self.next - self.loader.first) * self.loader.batch_size;
        Progress::new(done, self.loader.num_items(), Some("samples".into()))
    }
}

impl DataLoader<TokenBatch> for SampledLoader {
    fn iter<'a>(&'a self) -> Box<dyn DataLoaderIterator<TokenBatch> + 'a> {
        Box::new(SampledIter {
            loader: self,
            next: self.first,
        })
    }

    fn num_items(&self) -> usize {
        (self.end - self.first) * self.batch_size
    }

    fn to_device(&self, device: &Device) -> Arc<dyn DataLoader<TokenBatch>> {
        Arc::new(Self {
            device: device.clone(),
            ..self.clone()
        })
    }

    /// Samples `[start, end)` of the epoch, rounded to whole batches.
    fn slice(&self, start: usize, end: usize) -> Arc<dyn DataLoader<TokenBatch>> {
        let first = (self.first + start / self.batch_size).min(self.end);
        let end = (self.first + end / self.batch_size).clamp(first, self.end);
        Arc::new(Self {
            first,
            end,
            ..self.clone()
        })
    }
}

/// Trains `net` for `epochs` epochs with burn's `Learner` on `devices` (autodiff devices; one
/// worker each, gradients summed on the first), AdamW as [`crate::Trainer`] configures it at a
/// constant `config.learning_rate`. Artifacts (burn's experiment log) go to `dir`.
pub fn train_multi_device(
    net: LearnerNet,
    config: &TrainerConfig,
    train: SampledLoader,
    valid: SampledLoader,
    devices: Vec<Device>,
    epochs: usize,
    dir: &std::path::Path,
) -> LearningResult<LearnerNet> {
    let learner = Learner::new(net, optimizer(config), config.learning_rate);
    SupervisedTraining::new(dir, Arc::new(train), Arc::new(valid))
        .metric_train_numeric(LossMetric::new())
        .metric_valid_numeric(LossMetric::new())
        .summary()
        .num_epochs(epochs)
        .with_training_strategy(TrainingStrategy::Default(ExecutionStrategy::multi(
            devices,
            MultiDeviceOptim::OptimMainDevice,
        )))
        .launch(learner)
}
