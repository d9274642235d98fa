//! The networks: the recurrent generator of the paper (§II-A), its two ablations (mean
//! pooling over views, and a 3D-R2N2-style convolutional GRU), and the discriminator.
//!
//! Shapes, for a grid of m³ voxels (m = 32 or 64) and base width w:
//! - encoder, shared by every view: five 3D convolutions, m³ → 2³ with 8w channels;
//! - two fully connected layers: 8w·2³ → latent → latent;
//! - aggregation over the views (1..n, any order): an LSTM whose last hidden state
//!   (reshaped to hidden/8 channels at 2³) seeds the decoder; or the mean of the views'
//!   features; or a convolutional GRU over a 4³ grid of hidden states;
//! - decoder: five 3D (transposed) convolutions, → m/2³ with w channels;
//! - upscaling: a transposed convolution to m³ and a convolution to one channel, whose
//!   sigmoid is the occupancy probability. With `observations` (beyond the paper) that
//!   last convolution also sees, at full resolution, the union of the views' surfaces and
//!   the hull they leave (every voxel no view sees empty: space carving's answer), so the
//!   network corrects what was observed instead of redrawing it from a short code.
//!
//! The discriminator is six 3D convolutions, ReLU on five and a sigmoid on the last, m³ → 1.

use burn::module::{Module, Param, ParamId, RunningState};
use burn::nn::conv::{Conv3d, Conv3dConfig, ConvTranspose3d, ConvTranspose3dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, Initializer, Linear, LinearConfig, Lstm, LstmConfig,
    PaddingConfig3d,
};
use burn::tensor::activation::{leaky_relu, relu, sigmoid};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// How the generator combines its views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Aggregation {
    /// The paper's R-GAN: an LSTM over the sequence of view features.
    Lstm,
    /// Ablation: the mean of the view features, no recurrence.
    Mean,
    /// The 3D-R2N2 baseline: a 3D convolutional GRU over a 4³ grid of hidden states.
    Gru3d,
}

impl Aggregation {
    pub fn name(self) -> &'static str {
        match self {
            Aggregation::Lstm => "lstm",
            Aggregation::Mean => "mean",
            Aggregation::Gru3d => "gru3d",
        }
    }
}

/// Everything that fixes the shape of a generator and its discriminator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    /// Grid size m (32 or 64).
    pub size: usize,
    /// Base channel width w: the encoder's layers have w, 2w, 4w, 8w, 8w channels.
    pub width: usize,
    /// Size of each view's feature vector after the fully connected layers.
    pub latent: usize,
    /// LSTM hidden size (a multiple of 8: it is reshaped to hidden/8 channels at 2³).
    pub hidden: usize,
    pub aggregation: Aggregation,
    /// Whether each view also shows the space it sees to be empty: view voxels are +1 on
    /// the observed surface, −1 where seen empty and 0 where unseen. `false` gives the
    /// paper's surface-only views (1 and 0).
    pub free_space: bool,
    /// Whether the output layer also sees the observations pooled over the views (the
    /// surfaces' union and, with `free_space`, the carved hull).
    #[serde(default)]
    pub observations: bool,
}

impl NetworkConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.size != 32 && self.size != 64 {
            return Err(format!(
                "grid size {} is not supported: use 32 or 64",
                self.size
            ));
        }
        if self.width == 0 || self.latent == 0 {
            return Err("width and latent must be at least 1".into());
        }
        if self.hidden == 0 || self.hidden % 8 != 0 {
            return Err(format!(
                "hidden = {} must be a positive multiple of 8 (it is reshaped to hidden/8 channels on a 2³ grid)",
                self.hidden
            ));
        }
        Ok(())
    }

    /// Halvings from m³ to 2³.
    fn halvings(&self) -> usize {
        self.size.trailing_zeros() as usize - 1
    }
}

/// He initialisation, for layers followed by a ReLU. burn's default (PyTorch's, a
/// Kaiming gain of 1/√3) shrinks the signal at every layer: through this network's dozen
/// layers the encoder's gradients vanished (~1e-14).
fn he() -> Initializer {
    he_scaled(1.0)
}

fn he_scaled(scale: f64) -> Initializer {
    Initializer::KaimingUniform {
        gain: std::f64::consts::SQRT_2 * scale,
        fan_out_only: false,
    }
}

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out)
        .with_initializer(he())
        .init(device)
}

fn conv(channels: [usize; 2], kernel: usize, stride: usize, device: &Device) -> Conv3d {
    Conv3dConfig::new(channels, [kernel; 3])
        .with_initializer(he())
        .with_stride([stride; 3])
        .with_padding(PaddingConfig3d::Explicit(
            (kernel - stride).div_ceil(2),
            (kernel - stride).div_ceil(2),
            (kernel - stride).div_ceil(2),
        ))
        .init(device)
}

/// A stride-1 3×3×3 convolution (size kept) or a stride-2 4×4×4 one (size halved).
fn conv_layer(channels: [usize; 2], halve: bool, device: &Device) -> Conv3d {
    if halve {
        conv(channels, 4, 2, device)
    } else {
        conv(channels, 3, 1, device)
    }
}

/// A stride-2 4×4×4 transposed convolution (size doubled) or a stride-1 3×3×3 one.
fn up_layer(channels: [usize; 2], double: bool, device: &Device) -> ConvTranspose3d {
    let (kernel, stride): (usize, usize) = if double { (4, 2) } else { (3, 1) };
    // burn takes a transposed convolution's fan-in as out_channels·k³, but each output
    // sums in_channels·(k/stride)³ terms; scale the gain to the true fan-in.
    let assumed = (channels[1] * kernel.pow(3)) as f64;
    let actual = (channels[0] * (kernel / stride).pow(3)) as f64;
    ConvTranspose3dConfig::new(channels, [kernel; 3])
        .with_initializer(he_scaled((assumed / actual).sqrt()))
        .with_stride([stride; 3])
        .with_padding([1; 3])
        .init(device)
}

const SLOPE: f64 = 0.2;

/// Batch normalisation after each convolution of the generator (not the discriminator).
/// The paper does not say; without it the decoder's output barely depended on its input
/// after hundreds of steps (every object got the same mean shape), as 3D-GAN also found.
///
/// burn gives the running statistics random ids, which it writes into records; `buffers`
/// numbers them instead, so that the same weights give the same bytes.
fn batch_norm(channels: usize, buffers: &mut u64, device: &Device) -> BatchNorm {
    let mut norm = BatchNormConfig::new(channels).init(device);
    let mut next = |tensor| {
        *buffers += 1;
        RunningState::with_id(ParamId::from(*buffers), tensor)
    };
    norm.running_mean = next(norm.running_mean.value());
    norm.running_var = next(norm.running_var.value());
    norm
}

/// Five convolutions shared by every view, then two fully connected layers.
#[derive(Module, Debug)]
pub struct Encoder {
    convs: Vec<Conv3d>,
    norms: Vec<BatchNorm>,
    fc1: Linear,
    fc2: Linear,
}

impl Encoder {
    fn new(c: &NetworkConfig, buffers: &mut u64, device: &Device) -> Self {
        let w = c.width;
        let widths = [1, w, 2 * w, 4 * w, 8 * w, 8 * w];
        // m = 32 needs four halvings in five layers: the fourth keeps its size.
        let keep = if c.halvings() == 4 { Some(3) } else { None };
        let convs = (0..5)
            .map(|i| conv_layer([widths[i], widths[i + 1]], Some(i) != keep, device))
            .collect();
        Encoder {
            convs,
            norms: widths[1..]
                .iter()
                .map(|&c| batch_norm(c, buffers, device))
                .collect(),
            fc1: linear(8 * w * 8, c.latent, device),
            fc2: linear(c.latent, c.latent, device),
        }
    }

    /// [n, 1, m, m, m] → [n, latent]
    fn forward(&self, x: Tensor<5>) -> Tensor<2> {
        let mut x = x;
        for (conv, norm) in self.convs.iter().zip(&self.norms) {
            x = leaky_relu(norm.forward(conv.forward(x)), SLOPE);
        }
        let [n, ..] = x.dims();
        let x = leaky_relu(self.fc1.forward(x.reshape([n as i64, -1])), SLOPE);
        leaky_relu(self.fc2.forward(x), SLOPE)
    }
}

/// A convolutional GRU cell over a 4³ grid of hidden states (3D-R2N2): the gates see the
/// view's feature vector through a fully connected layer and the neighbouring hidden
/// states through 3×3×3 convolutions.
#[derive(Module, Debug)]
pub struct ConvGru {
    input: Linear,
    gates: Conv3d,
    candidate: Conv3d,
    channels: usize,
}

impl ConvGru {
    fn new(latent: usize, channels: usize, device: &Device) -> Self {
        ConvGru {
            input: linear(latent, 3 * channels * 64, device),
            gates: conv([channels, 2 * channels], 3, 1, device),
            candidate: conv([channels, channels], 3, 1, device),
            channels,
        }
    }

    /// [b, views, latent] → [b, channels, 4, 4, 4]
    fn forward(&self, features: Tensor<3>) -> Tensor<5> {
        let [b, views, _] = features.dims();
        let c = self.channels;
        let mut h = Tensor::<5>::zeros([b, c, 4, 4, 4], &features.device());
        for t in 0..views {
            let x = features.clone().narrow(1, t, 1).reshape([b as i64, -1]);
            let x = self.input.forward(x).reshape([b, 3 * c, 4, 4, 4]);
            let gates = self.gates.forward(h.clone());
            let update = sigmoid(x.clone().narrow(1, 0, c) + gates.clone().narrow(1, 0, c));
            let reset = sigmoid(x.clone().narrow(1, c, c) + gates.narrow(1, c, c));
            let candidate =
                (x.narrow(1, 2 * c, c) + self.candidate.forward(reset * h.clone())).tanh();
            h = h.clone() + update * (candidate - h);
        }
        h
    }
}

/// How the views' features become the decoder's input.
#[derive(Module, Debug)]
pub enum Aggregator {
    Lstm(Lstm),
    Mean(Linear),
    Gru3d(ConvGru),
}

/// Five (transposed) convolutions from the aggregated views to m/2³, then the two-layer
/// upscaling head to m³ logits.
#[derive(Module, Debug)]
pub struct Decoder {
    layers: Vec<ConvTranspose3d>,
    norms: Vec<BatchNorm>,
    upscale: ConvTranspose3d,
    upscale_norm: BatchNorm,
    output: Conv3d,
}

/// The observation channels the output layer sees with `NetworkConfig::observations`.
const OBSERVATION_CHANNELS: usize = 2;

/// The views [b, n, m, m, m] (+1 surface, −1 seen empty, 0 unseen) pooled over n:
/// [b, 2, m, m, m] with the union of the surfaces and the hull (1 where no view sees
/// empty space).
fn observations(views: Tensor<5>) -> Tensor<5> {
    let surface = views.clone().clamp_min(0.0).max_dim(1);
    let seen_empty = views.neg().clamp_min(0.0).max_dim(1);
    Tensor::cat(vec![surface, seen_empty.neg().add_scalar(1.0)], 1)
}

impl Decoder {
    /// `seed_channels` at 2³ (vector aggregators) or at 4³ (the GRU grid).
    fn new(
        c: &NetworkConfig,
        seed_channels: usize,
        seeded_at_4: bool,
        buffers: &mut u64,
        device: &Device,
    ) -> Self {
        let w = c.width;
        // From 4³ to m/2: log2(m) - 3 doublings among layers 2..5.
        let doublings = c.halvings() - 2;
        let mut layers = vec![up_layer([seed_channels, 8 * w], !seeded_at_4, device)];
        let mut norms = vec![batch_norm(8 * w, buffers, device)];
        let mut channels = 8 * w;
        for i in 0..4 {
            let double = i < doublings;
            let next = if double {
                (channels / 2).max(w)
            } else {
                channels
            };
            layers.push(up_layer([channels, next], double, device));
            norms.push(batch_norm(next, buffers, device));
            channels = next;
        }
        let last = (channels / 2).max(1);
        // Start near the occupancy of a typical grid (σ(−2) ≈ 12 %) rather than at 50 %:
        // otherwise the first hundreds of steps only learn that most voxels are empty.
        let extra = if c.observations {
            OBSERVATION_CHANNELS
        } else {
            0
        };
        let mut output = conv([last + extra, 1], 3, 1, device);
        output.bias = Some(Param::from_tensor(Tensor::full([1], -2.0, device)));
        if c.observations && c.free_space {
            // Start from the carved hull: its voxel adds +4 to the −2 of the bias, so the
            // untrained network already answers what carving does, and training learns
            // the corrections (the hidden concavities carving cannot see). Without free
            // space the hull is every voxel, and is no place to start from.
            let weight = output.weight.val();
            let shape = weight.dims();
            let mut values = weight.into_data().try_to_vec::<f32>().expect("f32 weights");
            let hull_centre = ((last + 1) * 27) + 13; // [0, last + 1, 1, 1, 1]
            values[hull_centre] = 4.0;
            output.weight = Param::from_tensor(Tensor::from_data(
                burn::tensor::TensorData::new(values, shape),
                device,
            ));
        }
        Decoder {
            layers,
            norms,
            upscale: up_layer([channels, last], true, device),
            upscale_norm: batch_norm(last, buffers, device),
            output,
        }
    }

    /// → [b, 1, m, m, m] logits; `observations` [b, 2, m, m, m] join the last layer.
    fn forward(&self, x: Tensor<5>, observations: Option<Tensor<5>>) -> Tensor<5> {
        let mut x = x;
        for (layer, norm) in self.layers.iter().zip(&self.norms) {
            x = relu(norm.forward(layer.forward(x)));
        }
        let x = relu(self.upscale_norm.forward(self.upscale.forward(x)));
        match observations {
            Some(o) => self.output.forward(Tensor::cat(vec![x, o], 1)),
            None => self.output.forward(x),
        }
    }
}

#[derive(Module, Debug)]
pub struct Generator {
    encoder: Encoder,
    aggregator: Aggregator,
    decoder: Decoder,
    #[module(skip)]
    observations: bool,
}

impl Generator {
    pub(crate) fn new(c: &NetworkConfig, device: &Device) -> Self {
        let w = c.width;
        let (aggregator, seed_channels, at_4) = match c.aggregation {
            Aggregation::Lstm => (
                Aggregator::Lstm(LstmConfig::new(c.latent, c.hidden, true).init(device)),
                c.hidden / 8,
                false,
            ),
            Aggregation::Mean => (
                Aggregator::Mean(linear(c.latent, c.hidden, device)),
                c.hidden / 8,
                false,
            ),
            Aggregation::Gru3d => (
                Aggregator::Gru3d(ConvGru::new(c.latent, 8 * w, device)),
                8 * w,
                true,
            ),
        };
        // Far above the parameters' ids (which `init_networks` numbers from 1).
        let mut buffers = 1 << 48;
        Generator {
            encoder: Encoder::new(c, &mut buffers, device),
            aggregator,
            decoder: Decoder::new(c, seed_channels, at_4, &mut buffers, device),
            observations: c.observations,
        }
    }

    /// Views [b, views, m, m, m] (0/1 occupancy) → occupancy logits [b, m, m, m].
    pub fn logits(&self, views: Tensor<5>) -> Tensor<4> {
        let [b, n, m, ..] = views.dims();
        let observed = self.observations.then(|| observations(views.clone()));
        let features = self.encoder.forward(views.reshape([b * n, 1, m, m, m]));
        let features = features.reshape([b as i64, n as i64, -1]);
        let seed = match &self.aggregator {
            Aggregator::Lstm(lstm) => {
                let (_, state) = lstm.forward(features, None);
                state.hidden.reshape([b as i64, -1, 2, 2, 2])
            }
            Aggregator::Mean(project) => {
                let pooled = features.mean_dim(1).reshape([b as i64, -1]);
                leaky_relu(project.forward(pooled), SLOPE).reshape([b as i64, -1, 2, 2, 2])
            }
            Aggregator::Gru3d(gru) => gru.forward(features),
        };
        self.decoder.forward(seed, observed).reshape([b, m, m, m])
    }

    /// Occupancy probabilities [b, m, m, m].
    pub fn probabilities(&self, views: Tensor<5>) -> Tensor<4> {
        sigmoid(self.logits(views))
    }
}

#[derive(Module, Debug)]
pub struct Discriminator {
    convs: Vec<Conv3d>,
}

impl Discriminator {
    pub(crate) fn new(c: &NetworkConfig, device: &Device) -> Self {
        let w = c.width;
        let widths = [1, w, 2 * w, 4 * w, 8 * w, 8 * w];
        let halvings = c.halvings();
        let mut convs: Vec<Conv3d> = (0..5)
            .map(|i| conv_layer([widths[i], widths[i + 1]], i < halvings, device))
            .collect();
        // 2³ → 1: one score per grid.
        convs.push(
            Conv3dConfig::new([8 * w, 1], [2; 3])
                .with_initializer(he())
                .init(device),
        );
        Discriminator { convs }
    }

    /// Grids [b, m, m, m] → the probability that each is a real solid, [b].
    pub fn forward(&self, grids: Tensor<4>) -> Tensor<1> {
        let [b, m, ..] = grids.dims();
        let mut x = grids.reshape([b, 1, m, m, m]);
        let last = self.convs.len() - 1;
        for (i, conv) in self.convs.iter().enumerate() {
            x = conv.forward(x);
            x = if i < last { relu(x) } else { sigmoid(x) };
        }
        x.reshape([b])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(size: usize, aggregation: Aggregation) -> NetworkConfig {
        NetworkConfig {
            size,
            width: 2,
            latent: 16,
            hidden: 16,
            aggregation,
            free_space: true,
            observations: false,
        }
    }

    #[test]
    fn shapes_hold_for_every_aggregation_and_grid_size() {
        let device = Device::flex();
        for size in [32, 64] {
            for (aggregation, observations) in [
                (Aggregation::Lstm, false),
                (Aggregation::Lstm, true),
                (Aggregation::Mean, false),
                (Aggregation::Gru3d, true),
            ] {
                let c = NetworkConfig {
                    observations,
                    ..config(size, aggregation)
                };
                let (g, d) = crate::init_networks(&c, 1, &device);
                for views in [1, 3] {
                    let x = Tensor::<5>::zeros([2, views, size, size, size], &device);
                    let p = g.probabilities(x);
                    assert_eq!(p.dims(), [2, size, size, size], "{aggregation:?} {size}");
                    assert_eq!(d.forward(p).dims(), [2]);
                }
            }
        }
    }

    #[test]
    fn the_observations_are_the_surfaces_union_and_the_carved_hull() {
        let device = Device::flex();
        // Two views of a 1×1×4 line of voxels: +1 surface, −1 seen empty, 0 unseen.
        let views = Tensor::<5>::from_data(
            burn::tensor::TensorData::new(
                vec![
                    1.0f32, -1.0, 0.0, 0.0, /* second view */ 0.0, 1.0, -1.0, 0.0,
                ],
                [1, 2, 1, 1, 4],
            ),
            &device,
        );
        let pooled = observations(views).into_data().try_to_vec::<f32>().unwrap();
        // The union of the surfaces, then the hull: voxels 1 and 2 are seen empty once.
        assert_eq!(pooled, vec![1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn bad_configs_are_refused() {
        let mut c = config(48, Aggregation::Lstm);
        assert!(c.validate().unwrap_err().contains("48"));
        c.size = 32;
        c.hidden = 12;
        assert!(c.validate().unwrap_err().contains("multiple of 8"));
    }
}
