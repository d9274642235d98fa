//! The R-GAN of the paper (§II-A) on burn: a recurrent generator that reconstructs a solid
//! occupancy grid from 1..n partial views, trained against a discriminator; its ablations
//! and the 3D-R2N2-style baseline share the code, selected by `aggregation`.
//!
//! - [`model`]: the networks and their shapes;
//! - [`train`]: the `rgan.train` stage (losses, Adam, checkpoints, the training log);
//! - [`reconstruct`]: the `reconstruct` stage, which outputs the shared
//!   `reconstructions` table with probabilities;
//! - `record`: networks as reproducible bytes (the `model` table);
//! - `data`: grids to tensors and back.
//!
//! The networks run on burn's pure-Rust `flex` CPU backend; the `tch` cargo feature runs
//! them on libtorch (2.5–3× faster on a CPU, but it needs torch installed) and `wgpu`
//! on a GPU. Pipelines do not change.

mod data;
pub mod model;
pub mod reconstruct;
mod record;
pub mod train;

pub use data::{Example, examples};
pub use model::{Aggregation, Discriminator, Generator, NetworkConfig};
pub use reconstruct::Reconstruct;
pub use record::{init_networks, load_generator, model_table};
pub use train::{Optimizers, RganTrain, StepLosses, TrainParams, mean_iou, train, train_step};

use burn::tensor::Device;

/// The backend [`compute_device`] picks under this build's features; it is part of the
/// neural stages' cache keys.
pub const BACKEND: &str = if cfg!(feature = "wgpu") {
    "wgpu"
} else if cfg!(feature = "tch") {
    "tch"
} else {
    "flex"
};

/// The device the networks run on: the GPU with the `wgpu` feature, else libtorch's CPU
/// with `tch`, else burn's pure-Rust CPU backend.
pub fn compute_device() -> Device {
    #[cfg(feature = "wgpu")]
    {
        Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
    }
    #[cfg(all(feature = "tch", not(feature = "wgpu")))]
    {
        Device::libtorch()
    }
    #[cfg(not(any(feature = "wgpu", feature = "tch")))]
    {
        Device::flex()
    }
}
