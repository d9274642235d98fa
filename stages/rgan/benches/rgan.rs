//! One `rgan.train` training step (its `train_step`: batch 8, 5 views, 32³) and inference
//! per object, on burn's CPU backend, for the paper-scale network of the `rgan.train`
//! defaults (generator and discriminator) and for the quickstart's model (free space,
//! observations, no discriminator). `bench/rgan_torch.py` times the first in PyTorch with
//! the same loss and Adam settings.
//!
//! cargo bench -p volgrasp-rgan

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use volgrasp_rgan::{BACKEND, Optimizers, TrainParams, compute_device, init_networks, train_step};

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[runs / 2]
}

fn main() {
    // `cargo test --all-targets` runs benches once without `--bench`: skip the timing then.
    if !std::env::args().any(|a| a == "--bench") {
        println!("benchmark skipped (run it with cargo bench)");
        return;
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let quickstart = TrainParams {
        width: 8,
        latent: 128,
        hidden: 256,
        adversarial_weight: 0.0,
        free_space: true,
        observations: true,
        ..TrainParams::default()
    };
    for (name, params) in [
        ("rgan.train defaults", TrainParams::default()),
        ("the quickstart's model", quickstart),
    ] {
        bench(name, &params, threads);
    }
}

/// `rgan.train`'s step (`train_step`: its loss, Adam settings and step sizes) on batch 8 of
/// 5 views at 32³, and inference per object.
fn bench(name: &str, params: &TrainParams, threads: usize) {
    let config = params.network(32);
    let device = compute_device().autodiff();
    let (mut generator, mut discriminator) = init_networks(&config, 1, &device);
    println!(
        "{name}: width {}, latent {}, hidden {}, free space {}, observations {}, adversarial weight {}; generator {} parameters, discriminator {}; {threads} threads",
        config.width,
        config.latent,
        config.hidden,
        config.free_space,
        config.observations,
        params.adversarial_weight,
        generator.num_params(),
        discriminator.num_params()
    );
    let (b, v, m) = (8, 5, 32);
    // Surface voxels 1; with free space, voxels seen empty −1.
    let views = |batch: usize, device: &Device| {
        let surface =
            Tensor::<5>::random([batch, v, m, m, m], Distribution::Bernoulli(0.05), device);
        if !params.free_space {
            return surface;
        }
        let free = Tensor::<5>::random([batch, v, m, m, m], Distribution::Bernoulli(0.4), device);
        surface.clone() - free * surface.neg().add_scalar(1.0)
    };
    let x = views(b, &device);
    let truth = Tensor::<4>::random([b, m, m, m], Distribution::Bernoulli(0.2), &device);
    let mut optimizers = Optimizers::new();
    let mut step = || {
        (generator, discriminator, _) = train_step(
            generator.clone(),
            discriminator.clone(),
            &mut optimizers,
            x.clone(),
            truth.clone(),
            params,
            1.0,
        );
    };
    step(); // warm-up
    let train_ms = median_ms(5, &mut step);

    let inference = generator.valid();
    let plain = compute_device();
    let (one, eight) = (views(1, &plain), views(8, &plain));
    let infer = |x: &Tensor<5>| {
        let _ = inference.probabilities(x.clone()).into_data();
    };
    infer(&one);
    let single_ms = median_ms(7, || infer(&one));
    let batched_ms = median_ms(5, || infer(&eight)) / 8.0;
    println!("burn {BACKEND}: train step (batch 8, 5 views) {train_ms:.0} ms");
    println!(
        "burn {BACKEND}: inference per object {single_ms:.1} ms at batch 1, {batched_ms:.1} ms at batch 8"
    );
}
