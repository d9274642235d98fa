//! One R-GAN training step (generator and discriminator, batch 8, 5 views, 32³) and
//! inference per object, on burn's CPU backend, with the paper-scale network (the
//! `rgan.train` defaults). `bench/rgan_torch.py` times the identical network in PyTorch.
//!
//! cargo bench -p volgrasp-rgan

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::sigmoid;
use burn::tensor::{Distribution, Tensor};
use volgrasp_rgan::{BACKEND, TrainParams, compute_device, init_networks};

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
    let config = TrainParams::default().network(32);
    let device = compute_device().autodiff();
    let (mut generator, mut discriminator) = init_networks(&config, 1, &device);
    println!(
        "network: width {}, latent {}, hidden {}; generator {} parameters, discriminator {}; {threads} threads",
        config.width,
        config.latent,
        config.hidden,
        generator.num_params(),
        discriminator.num_params()
    );
    let (b, v, m) = (8, 5, 32);
    let views = Tensor::<5>::random([b, v, m, m, m], Distribution::Bernoulli(0.05), &device);
    let truth = Tensor::<4>::random([b, m, m, m], Distribution::Bernoulli(0.2), &device);
    let mut opt_g = AdamConfig::new().init();
    let mut opt_d = AdamConfig::new().init();
    let mut step = || {
        let logits = generator.logits(views.clone());
        let fake = sigmoid(logits.clone());
        let d_loss = discriminator.forward(fake.clone().detach()).mean()
            - discriminator.forward(truth.clone()).mean();
        let grads = GradientsParams::from_grads(d_loss.backward(), &discriminator);
        discriminator = opt_d.step(1e-4, discriminator.clone(), grads);
        let bce = (fake.clone().clamp(1e-6, 1.0 - 1e-6).log() * truth.clone())
            .mean()
            .neg();
        let loss = bce - discriminator.forward(fake).mean().mul_scalar(0.05);
        let grads = GradientsParams::from_grads(loss.backward(), &generator);
        generator = opt_g.step(1e-3, generator.clone(), grads);
        let _ = generator.num_params();
    };
    step(); // warm-up
    let train_ms = median_ms(5, &mut step);

    let inference = generator.valid();
    let plain = compute_device();
    let one = Tensor::<5>::random([1, v, m, m, m], Distribution::Bernoulli(0.05), &plain);
    let eight = Tensor::<5>::random([8, v, m, m, m], Distribution::Bernoulli(0.05), &plain);
    let infer = |x: &Tensor<5>| {
        let _ = inference.probabilities(x.clone()).into_data();
    };
    infer(&one);
    let single_ms = median_ms(7, || infer(&one));
    let batched_ms = median_ms(5, || infer(&eight)) / 8.0;
    println!("burn {BACKEND}: train step (G + D, batch 8, 5 views) {train_ms:.0} ms");
    println!(
        "burn {BACKEND}: inference per object {single_ms:.1} ms at batch 1, {batched_ms:.1} ms at batch 8"
    );
}
