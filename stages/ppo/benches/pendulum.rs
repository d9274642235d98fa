//! PPO on Pendulum with the settings of `PpoParams::default()`: CPU time per environment
//! step and the deterministic policy's return as training goes. `bench/ppo_sb3.py` trains
//! Stable-Baselines3's PPO with the same settings on gymnasium's Pendulum-v1.
//!
//! cargo bench -p volgrasp-ppo --bench pendulum [-- STEPS SEED [--policy=FILE]]
//!
//! `--policy=FILE` writes the trained policy's weights (`ActorCritic::parameters`, as a
//! JSON list) for `bench/ppo_sb3.py --volgrasp-policy=FILE`, which scores both policies on
//! the same gymnasium episodes.

use std::time::Instant;

use volgrasp_ppo::pendulum::Pendulum;
use volgrasp_ppo::{Ppo, PpoParams};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    // `cargo test --all-targets` runs benches once without `--bench`: skip the timing then.
    if !args.iter().any(|a| a == "--bench") {
        println!("benchmark skipped (run it with cargo bench)");
        return;
    }
    let numbers: Vec<u64> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let total = numbers.first().map_or(200_000, |&n| n as usize);
    let seed = numbers.get(1).copied().unwrap_or(0);
    let mut ppo = Ppo::new(PpoParams::default(), total, |_| Pendulum::default(), seed).unwrap();
    let started = Instant::now();
    let mut eval = Pendulum::default();
    let mut next_report = 0;
    let mut training = 0.0;
    while ppo.steps < total {
        let t = Instant::now();
        ppo.train_until(ppo.steps + 1, |_| {});
        training += t.elapsed().as_secs_f64();
        if ppo.steps >= next_report {
            println!(
                "{:>7} steps: deterministic return {:8.1} ({:.1} s)",
                ppo.steps,
                ppo.evaluate(&mut eval, 10, 1000),
                started.elapsed().as_secs_f64()
            );
            next_report += 20_000;
        }
    }
    if let Some(file) = args.iter().find_map(|a| a.strip_prefix("--policy=")) {
        let weights: Vec<String> = ppo.net.parameters().iter().map(f32::to_string).collect();
        std::fs::write(file, format!("[{}]\n", weights.join(",")))
            .unwrap_or_else(|e| panic!("writing {file}: {e}"));
    }
    println!(
        "volgrasp PPO: {} steps in {training:.1} s of training: {:.1} µs per environment step; final return {:.1}",
        ppo.steps,
        1e6 * training / ppo.steps as f64,
        ppo.evaluate(&mut eval, 10, 1000)
    );
}
