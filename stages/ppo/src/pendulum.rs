//! gymnasium's `Pendulum-v1`: swing a pendulum up and keep it upright with a bounded
//! torque. Observation (cos θ, sin θ, θ̇), action the torque (clipped to ±2), reward
//! −(θ² + 0.1 θ̇² + 0.001 u²) with θ normalised to [−π, π), 200 steps an episode.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::{Environment, Step};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const STEPS: usize = 200;

#[derive(Debug, Clone, Default)]
pub struct Pendulum {
    theta: f64,
    speed: f64,
    t: usize,
}

impl Pendulum {
    fn observation(&self) -> Vec<f32> {
        vec![
            self.theta.cos() as f32,
            self.theta.sin() as f32,
            self.speed as f32,
        ]
    }
}

fn normalize(angle: f64) -> f64 {
    (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl Environment for Pendulum {
    fn observation_size(&self) -> usize {
        3
    }

    fn action_size(&self) -> usize {
        1
    }

    fn reset(&mut self, rng: &mut ChaCha8Rng) -> Vec<f32> {
        self.theta = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        self.speed = rng.random_range(-1.0..1.0);
        self.t = 0;
        self.observation()
    }

    fn save(&self) -> Vec<u8> {
        [
            self.theta.to_le_bytes(),
            self.speed.to_le_bytes(),
            (self.t as u64).to_le_bytes(),
        ]
        .concat()
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), String> {
        let word = |k: usize| -> Result<[u8; 8], String> {
            (state.get(8 * k..8 * k + 8).and_then(|w| w.try_into().ok()))
                .ok_or_else(|| format!("a pendulum's state is 24 bytes, not {}", state.len()))
        };
        self.theta = f64::from_le_bytes(word(0)?);
        self.speed = f64::from_le_bytes(word(1)?);
        self.t = u64::from_le_bytes(word(2)?) as usize;
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let u = (action[0] as f64).clamp(-MAX_TORQUE, MAX_TORQUE);
        let cost = normalize(self.theta).powi(2) + 0.1 * self.speed.powi(2) + 0.001 * u * u;
        // m = l = 1.
        self.speed = (self.speed + (3.0 * G / 2.0 * self.theta.sin() + 3.0 * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta += self.speed * DT;
        self.t += 1;
        Step {
            observation: self.observation(),
            reward: -cost,
            done: self.t >= STEPS,
        }
    }
}
