//! `rgan.train`: the generator and discriminator trained together, as the paper's eq. (4)
//! and a weighted reconstruction loss say, with per-epoch checkpoints.

use std::fs;
use std::path::Path;
use std::time::Instant;

use arrow_array::{Float64Array, RecordBatch, UInt32Array};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Tensor;
use burn::tensor::activation::sigmoid;
use rand::seq::SliceRandom;
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, report,
};
use volgrasp_reconstruction::metrics::{scorable, scores};
use volgrasp_reconstruction::{ViewProtocol, check_splits, selected, threshold_grid};

use crate::compute_device;
use crate::data::{Example, Sample, Symmetry, examples, predict, truth_tensor, views_tensor};
use crate::model::{Aggregation, Discriminator, Generator, NetworkConfig};
use crate::record::{from_bytes, init_networks, model_table, to_bytes};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainParams {
    /// Base channel width w (encoder w…8w, decoder 8w…w, discriminator w…8w). 16 gives
    /// the paper-scale network of about 5 M generator parameters; 8 a 1.4 M one that
    /// trains in minutes on a laptop CPU.
    pub width: usize,
    /// Each view's feature size after the two fully connected layers.
    pub latent: usize,
    /// The LSTM's hidden size (a multiple of 8).
    pub hidden: usize,
    /// `lstm` (the R-GAN), `mean` (mean pooling over views, an ablation) or `gru3d`
    /// (the 3D-R2N2-style convolutional GRU baseline).
    pub aggregation: Aggregation,
    /// Show the network the space each view sees to be empty beside its surface (the
    /// `free` grids of `partials`), so that more views can remove volume as well as add
    /// it. Off by default: the paper's views are surface only. On the quickstart it
    /// raised the unseen category's IoU at 5 views from 21 % to 39 % but lowered the test
    /// objects' from 52 % to 41 % (README).
    pub free_space: bool,
    /// Beyond the paper: the output layer also sees the views pooled at full resolution,
    /// the union of their surfaces and (with `free_space`) the hull they carve, so the
    /// network learns corrections to what is observed. Off by default (the paper's model).
    pub observations: bool,
    pub epochs: usize,
    pub batch_size: usize,
    /// Each batch sees a random number of views from 1 to this, in random order, so one
    /// model serves every view count. 1 trains a single-view model.
    pub max_views: usize,
    /// Draw a batch's k views spread over the scan, one from each k-th of it (then shuffled),
    /// as the evaluation's evenly spread views are; false draws any k of them.
    pub spread_views: bool,
    /// Adam's step size for the generator, at the first epoch; both step sizes then follow a
    /// cosine down to 5 % of it at the last, which settles the final weights.
    pub learning_rate: f64,
    /// Adam's step size for the discriminator.
    pub discriminator_learning_rate: f64,
    /// The weight of the adversarial term of eq. (4); 0 trains the generator alone (and no
    /// discriminator).
    pub adversarial_weight: f64,
    /// How much more a missed occupied voxel costs than a false one in the reconstruction
    /// loss: occupied voxels are the minority of a grid.
    pub occupied_weight: f64,
    /// Show each training object under a random one of the eight symmetries of the grid
    /// that keep the vertical axis (its views and solid alike): more shapes from few objects.
    pub augment: bool,
    /// Splits to train on.
    pub train_on: Vec<String>,
    /// Splits whose IoU (at `max_views` views, threshold 0.5) is measured after each epoch;
    /// the generator of the epoch where it is highest is the one kept (the last epoch's
    /// when these splits have no objects). Never the test objects: what is chosen on them
    /// is no longer a test.
    pub validate_on: Vec<String>,
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            width: 16,
            latent: 512,
            hidden: 512,
            aggregation: Aggregation::Lstm,
            free_space: false,
            observations: false,
            epochs: 40,
            batch_size: 8,
            max_views: 5,
            spread_views: true,
            learning_rate: 1e-3,
            discriminator_learning_rate: 1e-4,
            adversarial_weight: 0.05,
            occupied_weight: 2.0,
            augment: true,
            train_on: vec!["train".into()],
            validate_on: vec!["validation".into()],
        }
    }
}

impl TrainParams {
    pub fn network(&self, size: usize) -> NetworkConfig {
        NetworkConfig {
            size,
            width: self.width,
            latent: self.latent,
            hidden: self.hidden,
            aggregation: self.aggregation,
            free_space: self.free_space,
            observations: self.observations,
        }
    }
}

/// One line of the training log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: u32,
    /// Mean weighted binary cross-entropy per voxel.
    pub reconstruction_loss: f64,
    /// Mean of eq. (4) as the generator sees it: mean D(Y) − mean D(Ŷ).
    pub adversarial_loss: f64,
    /// Mean D(Ŷ) − mean D(Y), which the discriminator minimises.
    pub discriminator_loss: f64,
    pub validation_iou: f64,
}

pub struct Trained {
    pub config: NetworkConfig,
    /// The generator of the best validation epoch (the last without validation objects).
    pub generator: Generator,
    /// The epoch `generator` comes from.
    pub kept_epoch: u32,
    pub discriminator: Option<Discriminator>,
    pub log: Vec<EpochLog>,
}

pub struct RganTrain;

impl Stage for RganTrain {
    type Params = TrainParams;
    const KIND: &'static str = "rgan.train";
    const RESOURCES: volgrasp_api::Resources = volgrasp_api::Resources::HEAVY;
    // 3: keeps the generator of the best validation epoch. 4: the observation channels'
    // output weights start from the carved hull.
    const VERSION: u32 = 4;
    const DOC: &'static str = "Trains the R-GAN (or, by `aggregation`, its mean-pooling ablation or the 3D-R2N2 baseline) on the training objects' partial views: weighted BCE plus the adversarial term of eq. (4), Adam, 1..max_views views per batch; keeps the generator of the epoch with the best validation IoU; checkpoints after each epoch so an interrupted training resumes.";
    const INPUTS: &'static [Slot] = &[
        Slot::new(
            "partials",
            "the `grids` table of a `partials` stage: the inputs X_i",
        )
        .with_columns(volgrasp_api::columns::PARTIALS),
        Slot::new(
            "targets",
            "the `grids` table of a `voxels` stage: the solids Y",
        )
        .with_columns(volgrasp_api::columns::GRIDS),
        Slot::new("split", "the `split` table of a `split` stage")
            .with_columns(volgrasp_api::columns::SPLIT),
    ];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "model",
            "network (generator, discriminator), config (JSON), parameters, record (burnpack bytes)",
        ),
        Slot::new(
            "log",
            "epoch, reconstruction_loss, adversarial_loss, discriminator_loss, validation_iou",
        ),
    ];

    fn backend(&self) -> Option<&'static str> {
        Some(crate::BACKEND)
    }

    fn validate(&self, p: &TrainParams) -> Result<(), ParamError> {
        let positive = [
            ("width", p.width),
            ("latent", p.latent),
            ("epochs", p.epochs),
            ("batch_size", p.batch_size),
            ("max_views", p.max_views),
        ];
        for (name, value) in positive {
            if value == 0 {
                return Err(ParamError::new(name, "must be at least 1"));
            }
        }
        if p.hidden == 0 || p.hidden % 8 != 0 {
            return Err(ParamError::new(
                "hidden",
                format!("{} is not a positive multiple of 8", p.hidden),
            ));
        }
        let rates = [
            ("learning_rate", p.learning_rate),
            ("discriminator_learning_rate", p.discriminator_learning_rate),
            ("occupied_weight", p.occupied_weight),
        ];
        for (name, value) in rates {
            if !(value.is_finite() && value > 0.0) {
                return Err(ParamError::new(name, "must be a positive number"));
            }
        }
        if !(p.adversarial_weight.is_finite() && p.adversarial_weight >= 0.0) {
            return Err(ParamError::new(
                "adversarial_weight",
                "must be 0 (no discriminator) or positive",
            ));
        }
        check_splits("train_on", &p.train_on)?;
        check_splits("validate_on", &p.validate_on)
    }

    fn report(
        &self,
        p: &TrainParams,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        let log = results.output("log")?;
        let epochs = |title: &str, y_label: &str, series| report::Chart {
            title: title.into(),
            x_label: "epoch".into(),
            y_label: y_label.into(),
            style: report::ChartStyle::Lines,
            series,
            y_range: None,
        };
        let mut losses = vec![("reconstruction_loss", "reconstruction (weighted BCE)")];
        if p.adversarial_weight > 0.0 {
            losses.extend([
                ("adversarial_loss", "adversarial"),
                ("discriminator_loss", "discriminator"),
            ]);
        }
        let validation = report::columns_against(
            &log,
            "epoch",
            &[("validation_iou", "validation objects")],
            100.0,
        )?;
        let mut charts = vec![epochs(
            "Training losses by epoch",
            "loss",
            report::columns_against(&log, "epoch", &losses, 1.0)?,
        )];
        if validation[0].points.iter().any(|p| p.y.is_finite()) {
            charts.push(epochs(
                "Validation IoU by epoch (the best epoch's generator is kept)",
                "IoU %",
                validation,
            ));
        }
        Ok(report::Exhibits {
            charts,
            pictures: Vec::new(),
        })
    }

    fn run(&self, p: &TrainParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let partials = inputs.get("partials")?;
        let targets = inputs.get("targets")?;
        let train_set = examples(partials, targets, &selected(inputs, &p.train_on)?)?;
        let validation = examples(partials, targets, &selected(inputs, &p.validate_on)?)?;
        if p.validate_on.iter().any(|s| s == "test") {
            ctx.warn("validate_on includes `test`: the epoch kept is chosen on test objects, so their scores are no longer a fair test");
        }
        if validation.is_empty() {
            ctx.warn(&format!(
                "no objects in {:?} to validate on: the last epoch is kept, chosen by nothing",
                p.validate_on
            ));
        }
        let Some(first) = train_set.first() else {
            return Err(StageError::msg(format!(
                "the split has no objects in {:?} to train on",
                p.train_on
            )));
        };
        let config = p.network(first.truth.size());
        config.validate().map_err(StageError::msg)?;
        let started = Instant::now();
        let trained = train(p, &config, &train_set, &validation, ctx, None)?;
        let kept = &trained.log[trained.kept_epoch as usize - 1];
        let chosen = if validation.is_empty() {
            "the last: no validation objects".to_string()
        } else {
            format!(
                "IoU {:.1} % on {} validation objects",
                100.0 * kept.validation_iou,
                validation.len()
            )
        };
        let summary = format!(
            "{} ({} generator parameters) trained {} epochs on {} objects in {:.0} s; kept epoch {} (reconstruction loss {:.4}, {chosen})",
            config.aggregation.name(),
            trained.generator.num_params(),
            p.epochs,
            train_set.len(),
            started.elapsed().as_secs_f64(),
            trained.kept_epoch,
            kept.reconstruction_loss,
        );
        Ok(Outputs::new()
            .with(
                "model",
                model_table(
                    &trained.config,
                    &trained.generator,
                    trained.discriminator.as_ref(),
                )?,
            )
            .with("log", log_table(&trained.log)?)
            .summary(summary))
    }
}

/// Voxel-wise binary cross-entropy on logits, occupied voxels weighted `occupied_weight`:
/// −[w·y·log σ(z) + (1−y)·log(1−σ(z))] = (1−y)·z + (1 + (w−1)·y)·softplus(−z), with
/// softplus(−z) = log(1 + e^−|z|) + max(−z, 0) so that no exponential overflows.
fn weighted_bce(logits: Tensor<4>, truth: Tensor<4>, occupied_weight: f64) -> Tensor<1> {
    let softplus_neg =
        logits.clone().abs().neg().exp().log1p() + logits.clone().neg().clamp_min(0.0);
    let weight = truth
        .clone()
        .mul_scalar(occupied_weight - 1.0)
        .add_scalar(1.0);
    (truth.neg().add_scalar(1.0) * logits + weight * softplus_neg).mean()
}

/// The losses of one training step (the adversarial ones 0 without a discriminator).
pub struct StepLosses {
    pub reconstruction: f64,
    pub adversarial: f64,
    pub discriminator: f64,
}

/// One step of `rgan.train` on a batch of views `x` [b, n, m, m, m] and truths `y`
/// [b, m, m, m]: the discriminator's first when `p.adversarial_weight` > 0, then the
/// generator's on the weighted cross-entropy (plus the adversarial term), each at `decay`
/// times its step size. `cargo bench -p volgrasp-rgan` times exactly this.
pub fn train_step(
    generator: Generator,
    mut discriminator: Discriminator,
    optimizers: &mut Optimizers,
    x: Tensor<5>,
    y: Tensor<4>,
    p: &TrainParams,
    decay: f64,
) -> (Generator, Discriminator, StepLosses) {
    let mut losses = StepLosses {
        reconstruction: 0.0,
        adversarial: 0.0,
        discriminator: 0.0,
    };
    let logits = generator.logits(x);
    let reconstruction = weighted_bce(logits.clone(), y.clone(), p.occupied_weight);
    losses.reconstruction = scalar(reconstruction.clone());
    let loss = if p.adversarial_weight > 0.0 {
        let fake = sigmoid(logits.clone()).detach();
        let d_loss = discriminator.forward(fake).mean() - discriminator.forward(y.clone()).mean();
        losses.discriminator = scalar(d_loss.clone());
        let grads = GradientsParams::from_grads(d_loss.backward(), &discriminator);
        discriminator = optimizers.discriminator.step(
            p.discriminator_learning_rate * decay,
            discriminator,
            grads,
        );
        let real = discriminator.forward(y).mean().detach();
        let adversarial_loss = real - discriminator.forward(sigmoid(logits)).mean();
        losses.adversarial = scalar(adversarial_loss.clone());
        reconstruction + adversarial_loss.mul_scalar(p.adversarial_weight)
    } else {
        reconstruction
    };
    let grads = GradientsParams::from_grads(loss.backward(), &generator);
    let generator = optimizers
        .generator
        .step(p.learning_rate * decay, generator, grads);
    (generator, discriminator, losses)
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_scalar::<f32>() as f64
}

/// `rgan.train`'s Adam, one for each network.
pub struct Optimizers {
    generator: ModuleOptimizer,
    discriminator: ModuleOptimizer,
}

impl Default for Optimizers {
    fn default() -> Self {
        Self::new()
    }
}

impl Optimizers {
    pub fn new() -> Self {
        // β1 = 0.5 as GANs are usually trained; ε as in PyTorch rather than burn's 1e-5.
        let adam = || AdamConfig::new().with_beta_1(0.5).with_epsilon(1e-8).init();
        Optimizers {
            generator: adam(),
            discriminator: adam(),
        }
    }
}

/// Trains for `p.epochs` epochs, resuming from the context's checkpoint when there is
/// one. `stop_after` ends the training after that many epochs as an interruption would,
/// leaving its checkpoint behind (for tests).
pub fn train(
    p: &TrainParams,
    config: &NetworkConfig,
    train_set: &[Example],
    validation: &[Example],
    ctx: &Context,
    stop_after: Option<usize>,
) -> Result<Trained, StageError> {
    let device = compute_device().autodiff();
    let (mut generator, mut discriminator) = init_networks(config, ctx.seed(), &device);
    let mut optimizers = Optimizers::new();
    let mut log = Vec::new();
    let mut best: Option<Generator> = None;
    let adversarial = p.adversarial_weight > 0.0;
    let checkpoint = ctx.checkpoints().map(|dir| dir.join("training.ckpt"));
    if let Some(path) = &checkpoint
        && path.exists()
    {
        match read_checkpoint(
            path,
            generator.clone(),
            discriminator.clone(),
            Optimizers::new(),
        ) {
            Ok(resumed) => {
                let kept;
                (generator, discriminator, optimizers, log, kept) = resumed;
                best = Some(kept);
                ctx.note(&format!("resuming after epoch {}", log.len()));
            }
            Err(e) => ctx.warn(&format!("{e}; training starts over")),
        }
    }

    let steps_per_epoch = train_set.len().div_ceil(p.batch_size);
    let progress = ctx.progress(
        "steps",
        ((p.epochs - log.len().min(p.epochs)) * steps_per_epoch) as u64,
    );
    while log.len() < p.epochs {
        let epoch = log.len() as u32 + 1;
        let decay = cosine_decay(log.len(), p.epochs);
        let mut rng = ctx.rng(&[b"rgan.train epoch", &epoch.to_le_bytes()]);
        let mut order: Vec<usize> = (0..train_set.len()).collect();
        order.shuffle(&mut rng);
        let (mut reconstruction_sum, mut adversarial_sum, mut discriminator_sum) = (0.0, 0.0, 0.0);
        for chunk in order.chunks(p.batch_size) {
            ctx.check_cancelled()?;
            let fewest = chunk.iter().map(|&i| train_set[i].views.len()).min();
            let views = rng.random_range(1..=p.max_views.min(fewest.unwrap_or(1)));
            let batch: Vec<Sample> = chunk
                .iter()
                .map(|&i| {
                    let picked =
                        pick_views(train_set[i].views.len(), views, p.spread_views, &mut rng);
                    let symmetry = if p.augment {
                        Symmetry::nth(rng.random_range(0..Symmetry::ALL))
                    } else {
                        Symmetry::default()
                    };
                    Sample {
                        example: &train_set[i],
                        views: picked,
                        symmetry,
                    }
                })
                .collect();
            let x = views_tensor(&batch, p.free_space, &device);
            let y = truth_tensor(&batch, &device);
            let losses;
            (generator, discriminator, losses) =
                train_step(generator, discriminator, &mut optimizers, x, y, p, decay);
            reconstruction_sum += losses.reconstruction;
            adversarial_sum += losses.adversarial;
            discriminator_sum += losses.discriminator;
            progress.advance(1);
        }
        let n = steps_per_epoch as f64;
        let entry = EpochLog {
            epoch,
            reconstruction_loss: reconstruction_sum / n,
            adversarial_loss: adversarial_sum / n,
            discriminator_loss: discriminator_sum / n,
            validation_iou: mean_iou(
                &generator.valid(),
                validation,
                p.max_views,
                p.batch_size,
                p.free_space,
            )?,
        };
        // With no validation objects the IoU is undefined (NaN), not a score to print.
        let validation_note = match entry.validation_iou {
            iou if iou.is_nan() => "no validation objects".to_string(),
            iou => format!("validation IoU {:.1} %", 100.0 * iou),
        };
        ctx.note(&format!(
            "epoch {epoch}/{}: reconstruction {:.4}, adversarial {:+.4}, discriminator {:+.4}, {validation_note}",
            p.epochs,
            entry.reconstruction_loss,
            entry.adversarial_loss,
            entry.discriminator_loss,
        ));
        log.push(entry);
        if kept_epoch(&log) == epoch {
            best = Some(generator.valid());
        }
        if let Some(path) = &checkpoint {
            let kept = best.as_ref().expect("set after the first epoch");
            write_checkpoint(path, &generator, &discriminator, &optimizers, &log, kept)?;
        }
        if stop_after == Some(log.len()) && log.len() < p.epochs {
            return Err(StageError::Cancelled);
        }
    }
    Ok(Trained {
        config: *config,
        generator: best.unwrap_or_else(|| generator.valid()),
        kept_epoch: kept_epoch(&log),
        discriminator: adversarial.then(|| discriminator.valid()),
        log,
    })
}

/// The epoch whose generator is kept: the highest validation IoU, the earliest on a tie;
/// the last when nothing was validated (every IoU NaN).
fn kept_epoch(log: &[EpochLog]) -> u32 {
    let mut kept = log.last().map_or(0, |e| e.epoch);
    let mut best = f64::NEG_INFINITY;
    for e in log {
        if e.validation_iou > best {
            (best, kept) = (e.validation_iou, e.epoch);
        }
    }
    kept
}

/// `k` of a scan's `n` views in random order: one from each k-th of the scan when `spread`,
/// else any k.
fn pick_views(n: usize, k: usize, spread: bool, rng: &mut impl Rng) -> Vec<usize> {
    if spread {
        let mut picked: Vec<usize> = (0..k)
            .map(|i| rng.random_range(i * n / k..(i + 1) * n / k))
            .collect();
        picked.shuffle(rng);
        picked
    } else {
        let mut all: Vec<usize> = (0..n).collect();
        all.partial_shuffle(rng, k).0.to_vec()
    }
}

/// The step-size factor of epoch `done + 1` of `epochs`: 1 at the first, 0.05 at the last.
fn cosine_decay(done: usize, epochs: usize) -> f64 {
    let t = done as f64 / (epochs.max(2) - 1) as f64;
    0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// Mean IoU at threshold 0.5 of `examples` reconstructed from `views` evenly spread views.
pub fn mean_iou(
    generator: &Generator,
    examples: &[Example],
    views: usize,
    batch_size: usize,
    free_space: bool,
) -> Result<f64, StageError> {
    if examples.is_empty() {
        return Ok(f64::NAN);
    }
    let all: Vec<&Example> = examples.iter().collect();
    let predicted = predict(
        generator,
        &all,
        (views, ViewProtocol::Spread),
        batch_size,
        free_space,
        &compute_device(),
    )?;
    let ious: Vec<f64> = examples
        .iter()
        .zip(&predicted)
        .filter(|(example, _)| scorable(&example.truth))
        .map(|(example, p)| {
            let grid = threshold_grid(p, example.truth.size(), 0.5);
            scores(&grid, &example.truth).iou
        })
        .collect();
    Ok(ious.iter().sum::<f64>() / ious.len() as f64)
}

fn log_table(log: &[EpochLog]) -> Result<RecordBatch, StageError> {
    let each = |f: fn(&EpochLog) -> f64| Float64Array::from_iter_values(log.iter().map(f));
    TableBuilder::new()
        .column(
            "epoch",
            UInt32Array::from_iter_values(log.iter().map(|e| e.epoch)),
        )
        .column("reconstruction_loss", each(|e| e.reconstruction_loss))
        .column("adversarial_loss", each(|e| e.adversarial_loss))
        .column("discriminator_loss", each(|e| e.discriminator_loss))
        .column("validation_iou", each(|e| e.validation_iou))
        .build()
}

// A checkpoint: a magic line, then length-prefixed sections (generator, discriminator,
// their optimizer states, the log as JSON), then the blake3 hash of all that.
// 2: a sixth section, the generator of the best validation epoch so far.
const MAGIC: &[u8] = b"volgrasp rgan.train checkpoint 2\n";

fn write_checkpoint(
    path: &Path,
    generator: &Generator,
    discriminator: &Discriminator,
    optimizers: &Optimizers,
    log: &[EpochLog],
    best: &Generator,
) -> Result<(), StageError> {
    let optimizer_bytes = |o: &ModuleOptimizer| {
        o.into_bytes()
            .map(|b| b.to_vec())
            .map_err(|e| StageError::msg(format!("cannot serialise the optimizer: {e}")))
    };
    let sections = [
        to_bytes(generator)?,
        to_bytes(discriminator)?,
        optimizer_bytes(&optimizers.generator)?,
        optimizer_bytes(&optimizers.discriminator)?,
        serde_json::to_vec(log).expect("the log serialises"),
        to_bytes(best)?,
    ];
    let mut bytes = MAGIC.to_vec();
    for s in &sections {
        bytes.extend_from_slice(&(s.len() as u64).to_le_bytes());
        bytes.extend_from_slice(s);
    }
    let hash = blake3::hash(&bytes);
    bytes.extend_from_slice(hash.as_bytes());
    let io = |e: std::io::Error| {
        StageError::msg(format!("cannot write checkpoint {}: {e}", path.display()))
    };
    let dir = path.parent().expect("checkpoint files live in a folder");
    fs::create_dir_all(dir).map_err(io)?;
    let temp = path.with_extension("tmp");
    fs::write(&temp, &bytes).map_err(io)?;
    fs::rename(&temp, path).map_err(io)
}

/// The networks, optimizers and log to go on from, and the best generator so far.
type Resumed = (
    Generator,
    Discriminator,
    Optimizers,
    Vec<EpochLog>,
    Generator,
);

/// The training state saved in `path`, loaded into the given networks and optimizers.
fn read_checkpoint(
    path: &Path,
    generator: Generator,
    discriminator: Discriminator,
    optimizers: Optimizers,
) -> Result<Resumed, StageError> {
    let what = format!("checkpoint {}", path.display());
    let bytes = fs::read(path).map_err(|e| StageError::msg(format!("cannot read {what}: {e}")))?;
    let sections = split_checkpoint(&bytes)
        .ok_or_else(|| StageError::msg(format!("{what} is truncated or corrupt")))?;
    let best = from_bytes(generator.valid(), sections[5], &what)?;
    let generator = from_bytes(generator, sections[0], &what)?;
    let discriminator = from_bytes(discriminator, sections[1], &what)?;
    let optimizer = |o: ModuleOptimizer, b: &[u8]| {
        o.from_bytes(burn::tensor::Bytes::from_bytes_vec(b.to_vec()))
            .map_err(|e| StageError::msg(format!("{what}: optimizer state: {e}")))
    };
    let optimizers = Optimizers {
        generator: optimizer(optimizers.generator, sections[2])?,
        discriminator: optimizer(optimizers.discriminator, sections[3])?,
    };
    let log: Vec<EpochLog> = serde_json::from_slice(sections[4])
        .map_err(|e| StageError::msg(format!("{what}: log: {e}")))?;
    Ok((generator, discriminator, optimizers, log, best))
}

fn split_checkpoint(bytes: &[u8]) -> Option<Vec<&[u8]>> {
    let (content, hash) = bytes.split_at_checked(bytes.len().checked_sub(32)?)?;
    if blake3::hash(content).as_bytes() != hash {
        return None;
    }
    let mut rest = content.strip_prefix(MAGIC)?;
    let mut sections = Vec::new();
    while !rest.is_empty() {
        let (len, tail) = rest.split_at_checked(8)?;
        let len = u64::from_le_bytes(len.try_into().ok()?) as usize;
        let (section, tail) = tail.split_at_checked(len)?;
        sections.push(section);
        rest = tail;
    }
    (sections.len() == 6).then_some(sections)
}

#[cfg(test)]
mod tests {
    use super::*;
    use volgrasp_geometry::{GridSpec, VoxelGrid};
    use volgrasp_reconstruction::Member;

    /// Boxes of different sizes and places; each view shows one face layer of the box
    /// (what a depth camera on that side sees).
    fn boxes(count: usize) -> Vec<Example> {
        let m = 32;
        (0..count)
            .map(|i| {
                let lo = [4 + 2 * i, 6 + i, 5 + 3 * (i % 3)];
                let hi = [lo[0] + 10 + 2 * (i % 2), lo[1] + 14 - i, lo[2] + 12];
                let inside = |x: usize, y: usize, z: usize| {
                    (lo[0]..hi[0]).contains(&x)
                        && (lo[1]..hi[1]).contains(&y)
                        && (lo[2]..hi[2]).contains(&z)
                };
                let mut truth = VoxelGrid::new(m);
                let mut front = VoxelGrid::new(m);
                let mut side = VoxelGrid::new(m);
                // Seen empty: what lies in front of each view's face.
                let (mut front_free, mut side_free) = (VoxelGrid::new(m), VoxelGrid::new(m));
                for z in 0..m {
                    for y in 0..m {
                        for x in 0..m {
                            if x < lo[0] {
                                front_free.set(x, y, z);
                            }
                            if y < lo[1] {
                                side_free.set(x, y, z);
                            }
                            if inside(x, y, z) {
                                truth.set(x, y, z);
                                if x == lo[0] {
                                    front.set(x, y, z);
                                }
                                if y == lo[1] {
                                    side.set(x, y, z);
                                }
                            }
                        }
                    }
                }
                Example {
                    object_id: format!("box{i}"),
                    member: Member {
                        category: "boxes".into(),
                        split: "train".into(),
                    },
                    spec: GridSpec::centred(m, 0.32),
                    views: vec![front, side],
                    free: vec![front_free, side_free],
                    truth,
                }
            })
            .collect()
    }

    fn tiny(epochs: usize, adversarial_weight: f64) -> TrainParams {
        TrainParams {
            width: 4,
            latent: 32,
            hidden: 64,
            epochs,
            batch_size: 2,
            max_views: 2,
            learning_rate: 3e-3,
            adversarial_weight,
            ..TrainParams::default()
        }
    }

    fn model_bytes(t: &Trained) -> Vec<u8> {
        let table = model_table(&t.config, &t.generator, t.discriminator.as_ref()).unwrap();
        let records = volgrasp_api::column::<arrow_array::BinaryArray>(&table, "record").unwrap();
        records.iter().flatten().flatten().copied().collect()
    }

    #[test]
    fn spread_views_take_one_from_each_part_of_the_scan() {
        let mut rng = Context::quiet(1).rng(&[b"pick"]);
        for k in 1..=5 {
            for _ in 0..20 {
                let mut spread = pick_views(8, k, true, &mut rng);
                spread.sort();
                for (i, v) in spread.iter().enumerate() {
                    assert!((i * 8 / k..(i + 1) * 8 / k).contains(v), "{spread:?} of 8");
                }
                let mut any = pick_views(8, k, false, &mut rng);
                any.sort();
                any.dedup();
                assert!(any.len() == k && any.iter().all(|&v| v < 8), "{any:?}");
            }
        }
    }

    #[test]
    fn a_tiny_model_overfits_a_handful_of_objects() {
        let objects = boxes(4);
        let p = TrainParams {
            augment: false,
            ..tiny(60, 0.0)
        };
        let config = p.network(32);
        let t = train(&p, &config, &objects, &objects, &Context::quiet(1), None).unwrap();
        let first = t.log.first().unwrap().reconstruction_loss;
        let last = t.log.last().unwrap().reconstruction_loss;
        assert!(last < 0.25 * first, "loss {first} → {last}");
        let iou = mean_iou(&t.generator, &objects, 2, 4, true).unwrap();
        assert!(iou > 0.9, "IoU on the training objects {iou}; {:?}", t.log);
    }

    #[test]
    fn the_same_seed_gives_the_same_weights_and_a_resumed_training_equals_a_whole_one() {
        let objects = boxes(3);
        // With the observation channels too, so their start from the hull is trainable.
        let p = TrainParams {
            observations: true,
            free_space: true,
            ..tiny(3, 0.05)
        };
        let config = p.network(32);
        let whole = train(&p, &config, &objects, &objects, &Context::quiet(5), None).unwrap();
        // The generator kept is the best validation epoch's.
        let best = whole
            .log
            .iter()
            .max_by(|a, b| {
                a.validation_iou
                    .total_cmp(&b.validation_iou)
                    .then(b.epoch.cmp(&a.epoch))
            })
            .unwrap();
        assert_eq!(whole.kept_epoch, best.epoch, "{:?}", whole.log);
        let kept_iou =
            mean_iou(&whole.generator, &objects, p.max_views, p.batch_size, true).unwrap();
        assert_eq!(kept_iou, best.validation_iou);
        let again = train(&p, &config, &objects, &objects, &Context::quiet(5), None).unwrap();
        assert!(model_bytes(&whole) == model_bytes(&again));
        assert_eq!(whole.log, again.log);
        let other = train(&p, &config, &objects, &objects, &Context::quiet(6), None).unwrap();
        assert!(model_bytes(&whole) != model_bytes(&other));

        let dir = tempfile::tempdir().unwrap();
        let ctx = Context::quiet(5).with_checkpoints(dir.path());
        let stopped = train(&p, &config, &objects, &objects, &ctx, Some(1));
        assert!(matches!(stopped, Err(StageError::Cancelled)));
        assert!(dir.path().join("training.ckpt").exists());
        let resumed = train(&p, &config, &objects, &objects, &ctx, None).unwrap();
        assert_eq!(resumed.log, whole.log);
        assert!(model_bytes(&resumed) == model_bytes(&whole));
    }

    #[test]
    fn a_corrupt_checkpoint_is_set_aside_and_training_starts_over() {
        let objects = boxes(2);
        let p = tiny(1, 0.05);
        let config = p.network(32);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("training.ckpt"), b"not a checkpoint").unwrap();
        let ctx = Context::quiet(5).with_checkpoints(dir.path());
        let t = train(&p, &config, &objects, &objects, &ctx, None).unwrap();
        let fresh = train(&p, &config, &objects, &objects, &Context::quiet(5), None).unwrap();
        assert_eq!(t.log, fresh.log);
        assert!(model_bytes(&t) == model_bytes(&fresh));
    }
}
