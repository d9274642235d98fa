//! Proximal Policy Optimization (clipped surrogate, GAE) on burn's CPU backend.
//!
//! A Gaussian policy with a state-independent log standard deviation and a separate value
//! network, both two tanh layers, orthogonally initialised (gain √2, 0.01 on the policy's
//! output, 1 on the value's). What burn 0.22 does not offer is written here: the Gaussian
//! log-probability and entropy, and clipping by the global gradient norm (burn's
//! `GradientClipping::Norm` clips each parameter tensor apart).
//!
//! Everything random comes from one seeded ChaCha stream (initial weights, resets, action
//! noise, minibatch order), so a training is the same bytes for the same seed on the CPU;
//! [`Ppo::checkpoint`] and [`Ppo::resume`] carry a training across processes, so that a
//! resumed one is the same bytes as one that was never interrupted.
//! [`pendulum`] is gymnasium's Pendulum, on which the tests check that the algorithm
//! really learns.

pub mod pendulum;

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::ModuleRecord;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// An episodic environment with continuous observations and actions.
pub trait Environment {
    fn observation_size(&self) -> usize;
    fn action_size(&self) -> usize;
    /// Starts an episode; returns the first observation.
    fn reset(&mut self, rng: &mut ChaCha8Rng) -> Vec<f32>;
    /// Applies an action (unbounded: the environment clips or squashes it).
    fn step(&mut self, action: &[f32]) -> Step;
    /// Its state mid-episode, for a checkpoint; [`Environment::restore`] takes it back.
    fn save(&self) -> Vec<u8>;
    fn restore(&mut self, state: &[u8]) -> Result<(), String>;
}

/// What one step returned.
pub struct Step {
    pub observation: Vec<f32>,
    pub reward: f64,
    /// The episode ended (terminated or truncated); the next step starts a new one.
    pub done: bool,
}

/// PPO's settings; the defaults are the ones that solve Pendulum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoParams {
    /// Environments stepped side by side (default 4).
    pub envs: usize,
    /// Steps per environment per update (default 1024).
    pub steps_per_env: usize,
    /// Minibatch size (default 64).
    pub minibatch: usize,
    /// Passes over each rollout (default 10).
    pub epochs: usize,
    /// Discount (default 0.9).
    pub gamma: f64,
    /// GAE λ (default 0.95).
    pub lambda: f64,
    /// Adam's step size (default 1e-3), decayed linearly to 0 over the training.
    pub learning_rate: f64,
    /// Clip range of the probability ratio (default 0.2).
    pub clip: f64,
    /// Largest global gradient norm (default 0.5).
    pub max_grad_norm: f64,
    /// Weight of the value loss (default 0.5).
    pub value_weight: f64,
    /// Weight of the entropy bonus (default 0).
    pub entropy_weight: f64,
    /// Width of the hidden layers (default 64).
    pub hidden: usize,
}

impl Default for PpoParams {
    fn default() -> Self {
        PpoParams {
            envs: 4,
            steps_per_env: 1024,
            minibatch: 64,
            epochs: 10,
            gamma: 0.9,
            lambda: 0.95,
            learning_rate: 1e-3,
            clip: 0.2,
            max_grad_norm: 0.5,
            value_weight: 0.5,
            entropy_weight: 0.0,
            hidden: 64,
        }
    }
}

impl PpoParams {
    /// Names the first setting that cannot train.
    pub fn check(&self) -> Result<(), String> {
        for (name, v) in [
            ("envs", self.envs),
            ("steps_per_env", self.steps_per_env),
            ("minibatch", self.minibatch),
            ("epochs", self.epochs),
            ("hidden", self.hidden),
        ] {
            if v == 0 || v > 1 << 20 {
                return Err(format!("`{name}` = {v} must be in 1..={}", 1 << 20));
            }
        }
        for (name, v, lo, hi) in [
            ("gamma", self.gamma, 0.0, 1.0),
            ("lambda", self.lambda, 0.0, 1.0),
            ("learning_rate", self.learning_rate, 0.0, 1.0),
            ("clip", self.clip, 0.0, 10.0),
            ("max_grad_norm", self.max_grad_norm, 0.0, 1e6),
            ("value_weight", self.value_weight, 0.0, 1e3),
            ("entropy_weight", self.entropy_weight, 0.0, 1e3),
        ] {
            if !(v >= lo && v <= hi) {
                return Err(format!("`{name}` = {v} must be in [{lo}, {hi}]"));
            }
        }
        Ok(())
    }
}

/// A dense layer, `x W + b` with W stored [inputs, outputs].
#[derive(Module, Debug)]
struct Dense {
    weight: Param<Tensor<2>>,
    bias: Param<Tensor<1>>,
}

impl Dense {
    /// Orthogonal weights with `gain` (Gram–Schmidt on Gaussian draws), zero bias.
    fn orthogonal(
        inputs: usize,
        outputs: usize,
        gain: f64,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Dense {
        let (rows, cols) = (inputs.max(outputs), inputs.min(outputs));
        let mut basis: Vec<Vec<f64>> = Vec::with_capacity(cols);
        while basis.len() < cols {
            let mut v: Vec<f64> = (0..rows).map(|_| rng.sample(StandardNormal)).collect();
            for b in &basis {
                let d: f64 = v.iter().zip(b).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(b).for_each(|(x, y)| *x -= d * y);
            }
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            if norm > 1e-6 {
                basis.push(v.into_iter().map(|x| x / norm).collect());
            }
        }
        // basis[c][r] has orthonormal columns; W is [inputs, outputs].
        let weight: Vec<f32> = (0..inputs)
            .flat_map(|i| (0..outputs).map(move |o| (i, o)))
            .map(|(i, o)| {
                let x = if inputs >= outputs {
                    basis[o][i]
                } else {
                    basis[i][o]
                };
                (gain * x) as f32
            })
            .collect();
        Dense {
            weight: Param::from_data(TensorData::new(weight, [inputs, outputs]), device),
            bias: Param::from_data(TensorData::new(vec![0f32; outputs], [outputs]), device),
        }
    }

    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val()) + self.bias.val().unsqueeze::<2>()
    }

    fn values(&self) -> Vec<f32> {
        let mut out = self
            .weight
            .val()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 weights");
        out.extend(
            self.bias
                .val()
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32 bias"),
        );
        out
    }
}

/// tanh as 2σ(2x) − 1. burn's CPU backend evaluates `tanh` with libm's scalar `tanhf`
/// (about 20 ns an element here), which took 40 % of a training; the logistic function
/// goes through `expf` (about 7 ns), and the two scalings cost less than that.
fn tanh(x: Tensor<2>) -> Tensor<2> {
    sigmoid(x.mul_scalar(2.0)).mul_scalar(2.0).sub_scalar(1.0)
}

/// The policy (mean of a Gaussian, and its log standard deviation) and the value function.
#[derive(Module, Debug)]
pub struct ActorCritic {
    actor: [Dense; 3],
    critic: [Dense; 3],
    log_std: Param<Tensor<1>>,
}

impl ActorCritic {
    fn new(
        observations: usize,
        actions: usize,
        hidden: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Self {
        let root2 = std::f64::consts::SQRT_2;
        let mut layers = |out_gain: f64, outputs: usize| {
            [
                Dense::orthogonal(observations, hidden, root2, rng, device),
                Dense::orthogonal(hidden, hidden, root2, rng, device),
                Dense::orthogonal(hidden, outputs, out_gain, rng, device),
            ]
        };
        let actor = layers(0.01, actions);
        let critic = layers(1.0, 1);
        ActorCritic {
            actor,
            critic,
            log_std: Param::from_data(TensorData::new(vec![0f32; actions], [actions]), device),
        }
    }

    fn mlp(layers: &[Dense; 3], x: Tensor<2>) -> Tensor<2> {
        let h = tanh(layers[0].forward(x));
        let h = tanh(layers[1].forward(h));
        layers[2].forward(h)
    }

    /// The policy's mean action for a batch of observations.
    pub fn mean(&self, observations: Tensor<2>) -> Tensor<2> {
        Self::mlp(&self.actor, observations)
    }

    /// The value of a batch of observations, [batch].
    pub fn value(&self, observations: Tensor<2>) -> Tensor<1> {
        let rows = observations.dims()[0];
        Self::mlp(&self.critic, observations).reshape([rows])
    }

    /// The network whose [`parameters`](Self::parameters) are `values`.
    pub fn from_parameters(
        observations: usize,
        actions: usize,
        hidden: usize,
        values: &[f32],
    ) -> Result<ActorCritic, String> {
        let device = Device::flex();
        let shapes = [
            (observations, hidden),
            (hidden, hidden),
            (hidden, actions),
            (observations, hidden),
            (hidden, hidden),
            (hidden, 1),
        ];
        let expected: usize = shapes.iter().map(|(i, o)| i * o + o).sum::<usize>() + actions;
        if values.len() != expected || values.iter().any(|v| !v.is_finite()) {
            return Err(format!(
                "a policy of {observations} inputs, {hidden} hidden and {actions} outputs has {expected} finite weights, not {} values",
                values.len()
            ));
        }
        let mut at = 0;
        let mut take = |n: usize| {
            at += n;
            values[at - n..at].to_vec()
        };
        let mut dense = |(i, o): (usize, usize)| Dense {
            weight: Param::from_data(TensorData::new(take(i * o), [i, o]), &device),
            bias: Param::from_data(TensorData::new(take(o), [o]), &device),
        };
        let actor = [dense(shapes[0]), dense(shapes[1]), dense(shapes[2])];
        let critic = [dense(shapes[3]), dense(shapes[4]), dense(shapes[5])];
        let log_std = Param::from_data(TensorData::new(take(actions), [actions]), &device);
        Ok(ActorCritic {
            actor,
            critic,
            log_std,
        })
    }

    /// The deterministic action (the policy's mean) for one observation.
    pub fn act(&self, observation: &[f32]) -> Vec<f32> {
        let device = self.log_std.val().device();
        let x = Tensor::from_data(
            TensorData::new(observation.to_vec(), [1, observation.len()]),
            &device,
        );
        self.mean(x)
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 tensors")
    }

    /// Every weight, in a fixed order: the policy's bytes.
    pub fn parameters(&self) -> Vec<f32> {
        let mut out: Vec<f32> = self
            .actor
            .iter()
            .chain(&self.critic)
            .flat_map(Dense::values)
            .collect();
        out.extend(
            self.log_std
                .val()
                .into_data()
                .try_to_vec::<f32>()
                .expect("f32 log std"),
        );
        out
    }

    /// Scales the gradients so that their global norm is at most `max_norm`.
    fn clip_gradients(&self, grads: &mut GradientsParams, max_norm: f64) {
        let mut ids2 = Vec::new();
        let mut ids1 = vec![self.log_std.id];
        for d in self.actor.iter().chain(&self.critic) {
            ids2.push(d.weight.id);
            ids1.push(d.bias.id);
        }
        let square = |t: Tensor<1>| t.into_scalar::<f32>() as f64;
        let mut total = 0.0;
        for id in &ids2 {
            if let Some(g) = grads.get::<2>(*id) {
                total += square(g.square().sum());
            }
        }
        for id in &ids1 {
            if let Some(g) = grads.get::<1>(*id) {
                total += square(g.square().sum());
            }
        }
        let norm = total.sqrt();
        if norm <= max_norm || !norm.is_finite() {
            return;
        }
        let factor = (max_norm / (norm + 1e-6)) as f32;
        for id in ids2 {
            if let Some(g) = grads.remove::<2>(id) {
                grads.register(id, g.mul_scalar(factor));
            }
        }
        for id in ids1 {
            if let Some(g) = grads.remove::<1>(id) {
                grads.register(id, g.mul_scalar(factor));
            }
        }
    }
}

/// log N(a; μ, σ) summed over the action's dimensions, per row.
fn log_prob(actions: Tensor<2>, mean: Tensor<2>, log_std: Tensor<1>) -> Tensor<1> {
    let [rows, dims] = actions.dims();
    let log_std = log_std.unsqueeze::<2>();
    let z = (actions - mean) / log_std.clone().exp();
    let per_dim = z.square().mul_scalar(-0.5) - log_std;
    per_dim
        .sum_dim(1)
        .reshape([rows])
        .sub_scalar(0.5 * dims as f64 * (2.0 * std::f64::consts::PI).ln())
}

/// What one update did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UpdateLog {
    pub update: usize,
    pub steps: usize,
    /// Mean return of the episodes that ended during this update's rollout.
    pub mean_return: Option<f64>,
    pub policy_loss: f64,
    pub value_loss: f64,
}

/// A PPO learner and its environments.
pub struct Ppo<E: Environment> {
    pub params: PpoParams,
    pub net: ActorCritic,
    optimizer: ModuleOptimizer,
    envs: Vec<E>,
    observations: Vec<Vec<f32>>,
    episode_returns: Vec<f64>,
    rng: ChaCha8Rng,
    device: Device,
    /// The environment steps the step size decays over.
    horizon: usize,
    pub steps: usize,
    pub updates: usize,
}

/// What a checkpoint keeps besides the network and the optimizer.
#[derive(Serialize, Deserialize)]
struct TrainingState {
    rng_seed: [u8; 32],
    rng_stream: u64,
    /// A u128, as text (JSON numbers are not that wide everywhere).
    rng_word_pos: String,
    observations: Vec<Vec<f32>>,
    episode_returns: Vec<f64>,
    envs: Vec<Vec<u8>>,
    steps: usize,
    updates: usize,
}

/// Gives a network's parameters the ids 1, 2, … in traversal order. burn draws them at
/// random, and Adam's state is keyed by them: a resumed training rebuilds the network, and
/// must find the ids its optimizer state names.
struct Renumber(u64);

impl ModuleMapper for Renumber {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, tensor, mapper) = param.consume();
        self.0 += 1;
        Param::from_mapped_value(ParamId::from(self.0), tensor, mapper)
    }
}

impl<E: Environment> Ppo<E> {
    /// A learner with `params.envs` environments made by `make_env`, seeded by `seed`,
    /// whose step size decays linearly to 0 over `horizon` environment steps.
    pub fn new(
        params: PpoParams,
        horizon: usize,
        mut make_env: impl FnMut(usize) -> E,
        seed: u64,
    ) -> Result<Self, String> {
        params.check()?;
        let device = Device::flex().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut envs: Vec<E> = (0..params.envs).map(&mut make_env).collect();
        let (obs, act) = (envs[0].observation_size(), envs[0].action_size());
        let net =
            ActorCritic::new(obs, act, params.hidden, &mut rng, &device).map(&mut Renumber(0));
        let observations = envs.iter_mut().map(|e| e.reset(&mut rng)).collect();
        Ok(Ppo {
            optimizer: AdamConfig::new().with_epsilon(1e-5).init(),
            episode_returns: vec![0.0; params.envs],
            params,
            net,
            envs,
            observations,
            rng,
            device,
            horizon: horizon.max(1),
            steps: 0,
            updates: 0,
        })
    }

    fn batch(rows: &[Vec<f32>], device: &Device) -> Tensor<2> {
        let width = rows[0].len();
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_data(TensorData::new(flat, [rows.len(), width]), device)
    }

    fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().expect("f32 tensors")
    }

    /// Collects one rollout and learns from it; `learning_rate` is this update's step size.
    pub fn update(&mut self, learning_rate: f64) -> UpdateLog {
        let p = self.params.clone();
        let (n_env, n_step) = (p.envs, p.steps_per_env);
        let act = self.envs[0].action_size();
        let mut obs_buf: Vec<Vec<f32>> = Vec::with_capacity(n_env * n_step);
        let mut act_buf: Vec<Vec<f32>> = Vec::with_capacity(n_env * n_step);
        let (mut logp_buf, mut value_buf, mut reward_buf, mut done_buf) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut finished = Vec::new();
        let std: Vec<f32> = Self::to_vec(self.net.log_std.val().exp());
        // The rollout needs no gradients: the same network on the plain backend records no
        // autodiff graph, and computes the same numbers.
        let (policy, plain) = (self.net.valid(), Device::flex());
        for _ in 0..n_step {
            let x = Self::batch(&self.observations, &plain);
            let mean = Self::to_vec(policy.mean(x.clone()));
            let values = Self::to_vec(policy.value(x));
            for e in 0..n_env {
                let action: Vec<f32> = (0..act)
                    .map(|k| mean[e * act + k] + std[k] * self.rng.sample::<f32, _>(StandardNormal))
                    .collect();
                let logp: f64 = (0..act)
                    .map(|k| {
                        let z = ((action[k] - mean[e * act + k]) / std[k]) as f64;
                        -0.5 * z * z
                            - (std[k] as f64).ln()
                            - 0.5 * (2.0 * std::f64::consts::PI).ln()
                    })
                    .sum();
                let step = self.envs[e].step(&action);
                obs_buf.push(std::mem::take(&mut self.observations[e]));
                act_buf.push(action);
                logp_buf.push(logp as f32);
                value_buf.push(values[e] as f64);
                reward_buf.push(step.reward);
                done_buf.push(step.done);
                self.episode_returns[e] += step.reward;
                self.observations[e] = if step.done {
                    finished.push(self.episode_returns[e]);
                    self.episode_returns[e] = 0.0;
                    self.envs[e].reset(&mut self.rng)
                } else {
                    step.observation
                };
            }
        }
        self.steps += n_env * n_step;
        // GAE over each environment's column (rows are step-major: row = t * n_env + e).
        let last = Self::to_vec(policy.value(Self::batch(&self.observations, &plain)));
        let mut advantages = vec![0.0; n_env * n_step];
        for e in 0..n_env {
            let mut gae = 0.0;
            for t in (0..n_step).rev() {
                let i = t * n_env + e;
                let next_value = if done_buf[i] {
                    0.0
                } else if t + 1 < n_step {
                    value_buf[i + n_env]
                } else {
                    last[e] as f64
                };
                let carry = if done_buf[i] { 0.0 } else { 1.0 };
                let delta = reward_buf[i] + p.gamma * next_value - value_buf[i];
                gae = delta + p.gamma * p.lambda * carry * gae;
                advantages[i] = gae;
            }
        }
        let returns: Vec<f32> = advantages
            .iter()
            .zip(&value_buf)
            .map(|(a, v)| (a + v) as f32)
            .collect();
        // Normalized over the whole batch (a minibatch of equal advantages would divide by 0).
        let n = advantages.len() as f64;
        let mu = advantages.iter().sum::<f64>() / n;
        let sd = (advantages.iter().map(|a| (a - mu).powi(2)).sum::<f64>() / n).sqrt();
        let normalized: Vec<f32> = advantages
            .iter()
            .map(|a| ((a - mu) / (sd + 1e-8)) as f32)
            .collect();

        let mut order: Vec<usize> = (0..obs_buf.len()).collect();
        let (mut policy_loss, mut value_loss, mut batches) = (0.0, 0.0, 0);
        for _ in 0..p.epochs {
            order.shuffle(&mut self.rng);
            for chunk in order.chunks(p.minibatch) {
                let obs: Vec<Vec<f32>> = chunk.iter().map(|&i| obs_buf[i].clone()).collect();
                let acts: Vec<Vec<f32>> = chunk.iter().map(|&i| act_buf[i].clone()).collect();
                let pick = |v: &[f32]| -> Tensor<1> {
                    let data: Vec<f32> = chunk.iter().map(|&i| v[i]).collect();
                    Tensor::from_data(TensorData::new(data, [chunk.len()]), &self.device)
                };
                let (old_logp, adv, ret) = (pick(&logp_buf), pick(&normalized), pick(&returns));
                let x = Self::batch(&obs, &self.device);
                let logp = log_prob(
                    Self::batch(&acts, &self.device),
                    self.net.mean(x.clone()),
                    self.net.log_std.val(),
                );
                let ratio = (logp - old_logp).exp();
                let surrogate = (ratio.clone() * adv.clone())
                    .min_pair(ratio.clamp(1.0 - p.clip, 1.0 + p.clip) * adv);
                let pg = surrogate.mean().neg();
                let v = (self.net.value(x) - ret).square().mean().mul_scalar(0.5);
                let entropy = self.net.log_std.val().sum();
                let loss = pg.clone() + v.clone().mul_scalar(p.value_weight)
                    - entropy.mul_scalar(p.entropy_weight);
                policy_loss += pg.into_scalar::<f32>() as f64;
                value_loss += v.into_scalar::<f32>() as f64;
                batches += 1;
                let mut grads = GradientsParams::from_grads(loss.backward(), &self.net);
                self.net.clip_gradients(&mut grads, p.max_grad_norm);
                // Cloning a module clones handles to its tensors, not their data.
                self.net = self.optimizer.step(learning_rate, self.net.clone(), grads);
            }
        }
        self.updates += 1;
        UpdateLog {
            update: self.updates,
            steps: self.steps,
            mean_return: (!finished.is_empty())
                .then(|| finished.iter().sum::<f64>() / finished.len() as f64),
            policy_loss: policy_loss / batches as f64,
            value_loss: value_loss / batches as f64,
        }
    }

    /// Trains until at least `steps` environment steps have been taken.
    pub fn train_until(&mut self, steps: usize, mut on_update: impl FnMut(&UpdateLog)) {
        while self.steps < steps {
            let left = 1.0 - self.steps as f64 / self.horizon as f64;
            let log = self.update(self.params.learning_rate * left.max(0.0));
            on_update(&log);
        }
    }

    /// Everything [`Ppo::resume`] needs to go on from here: the network, Adam's moments,
    /// the random stream's position, the environments mid-episode and the counters.
    pub fn checkpoint(&self) -> Result<Vec<u8>, String> {
        let net = (self.net.clone().into_record().into_bytes())
            .map_err(|e| format!("cannot serialise the network: {e}"))?;
        let optimizer = (self.optimizer.into_bytes())
            .map_err(|e| format!("cannot serialise the optimizer: {e}"))?;
        let state = TrainingState {
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            observations: self.observations.clone(),
            episode_returns: self.episode_returns.clone(),
            envs: self.envs.iter().map(Environment::save).collect(),
            steps: self.steps,
            updates: self.updates,
        };
        let state = serde_json::to_vec(&state).expect("the state serialises");
        let mut bytes = Vec::new();
        for section in [&net[..], &optimizer[..], &state] {
            bytes.extend_from_slice(&(section.len() as u64).to_le_bytes());
            bytes.extend_from_slice(section);
        }
        Ok(bytes)
    }

    /// Goes on from a [`Ppo::checkpoint`] of a learner made with the same params,
    /// environments and seed.
    pub fn resume(&mut self, bytes: &[u8]) -> Result<(), String> {
        let mut rest = bytes;
        let mut sections = Vec::new();
        while !rest.is_empty() {
            let (len, tail) = rest.split_at_checked(8).ok_or("a truncated checkpoint")?;
            let len = u64::from_le_bytes(len.try_into().expect("8 bytes")) as usize;
            let (section, tail) = tail.split_at_checked(len).ok_or("a truncated checkpoint")?;
            sections.push(section);
            rest = tail;
        }
        let [net, optimizer, state] = sections[..] else {
            return Err(format!(
                "a checkpoint of 3 sections, not {}",
                sections.len()
            ));
        };
        let state: TrainingState =
            serde_json::from_slice(state).map_err(|e| format!("its state: {e}"))?;
        if state.envs.len() != self.envs.len() || state.observations.len() != self.envs.len() {
            return Err(format!(
                "it has {} environments, this training {}",
                state.envs.len(),
                self.envs.len()
            ));
        }
        let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(net.to_vec()))
            .map_err(|e| format!("its network: {e}"))?;
        let net = (self.net.clone().try_load_record(record))
            .map_err(|e| format!("its network does not fit this one: {e}"))?;
        let optimizer = (self.optimizer.clone())
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optimizer.to_vec()))
            .map_err(|e| format!("its optimizer state: {e}"))?;
        for (env, saved) in self.envs.iter_mut().zip(&state.envs) {
            env.restore(saved)?;
        }
        let mut rng = ChaCha8Rng::from_seed(state.rng_seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(
            (state.rng_word_pos.parse())
                .map_err(|_| format!("its random stream position {:?}", state.rng_word_pos))?,
        );
        self.net = net;
        self.optimizer = optimizer;
        self.rng = rng;
        self.observations = state.observations;
        self.episode_returns = state.episode_returns;
        self.steps = state.steps;
        self.updates = state.updates;
        Ok(())
    }

    /// The mean return of the deterministic policy (its mean action) over `episodes`
    /// episodes of a fresh environment seeded by `seed`.
    pub fn evaluate(&self, env: &mut E, episodes: usize, seed: u64) -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut total = 0.0;
        let policy = self.net.valid();
        for _ in 0..episodes {
            let mut obs = env.reset(&mut rng);
            loop {
                let action = policy.act(&obs);
                let step = env.step(&action);
                total += step.reward;
                if step.done {
                    break;
                }
                obs = step.observation;
            }
        }
        total / episodes as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pendulum::Pendulum;

    fn learner(seed: u64) -> Ppo<Pendulum> {
        Ppo::new(PpoParams::default(), 200_000, |_| Pendulum::default(), seed).unwrap()
    }

    #[test]
    fn orthogonal_layers_have_orthonormal_columns_times_the_gain() {
        let device = Device::flex();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let d = Dense::orthogonal(8, 3, 2.0, &mut rng, &device);
        let w = d.weight.val().into_data().try_to_vec::<f32>().unwrap();
        for a in 0..3 {
            for b in 0..3 {
                let dot: f32 = (0..8).map(|i| w[i * 3 + a] * w[i * 3 + b]).sum();
                let expected = if a == b { 4.0 } else { 0.0 };
                assert!((dot - expected).abs() < 1e-4, "{a} {b} {dot}");
            }
        }
    }

    #[test]
    fn log_prob_matches_the_gaussian_density() {
        let device = Device::flex();
        let t = |v: Vec<f32>, n| Tensor::<2>::from_data(TensorData::new(v, [1, n]), &device);
        let lp = log_prob(
            t(vec![1.0, -0.5], 2),
            t(vec![0.0, 0.0], 2),
            Tensor::from_data(TensorData::new(vec![0.0f32, (2.0f32).ln()], [2]), &device),
        );
        let got = lp.into_scalar::<f32>() as f64;
        let n = |x: f64, s: f64| {
            -0.5 * (x / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
        };
        assert!((got - (n(1.0, 1.0) + n(-0.5, 2.0))).abs() < 1e-5, "{got}");
    }

    #[test]
    fn a_policy_reads_back_from_its_parameters() {
        let ppo = learner(3);
        let values = ppo.net.parameters();
        let back = ActorCritic::from_parameters(3, 1, 64, &values).unwrap();
        assert_eq!(back.parameters(), values);
        let obs = [0.5, -0.2, 0.1];
        assert_eq!(back.act(&obs), ppo.net.act(&obs));
        assert!(ActorCritic::from_parameters(3, 1, 64, &values[1..]).is_err());
    }

    #[test]
    fn the_same_seed_gives_the_same_weights() {
        let small = PpoParams {
            steps_per_env: 64,
            epochs: 2,
            ..PpoParams::default()
        };
        let run = |seed| {
            let mut ppo = Ppo::new(small.clone(), 512, |_| Pendulum::default(), seed).unwrap();
            ppo.train_until(512, |_| {});
            ppo.net.parameters()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn a_resumed_training_ends_with_the_weights_of_an_uninterrupted_one() {
        let small = PpoParams {
            steps_per_env: 64,
            epochs: 2,
            ..PpoParams::default()
        };
        let make = || Ppo::new(small.clone(), 1536, |_| Pendulum::default(), 9).unwrap();
        let mut whole = make();
        whole.train_until(512, |_| {});
        let checkpoint = whole.checkpoint().unwrap();
        whole.train_until(1024, |_| {});

        // Another process: a learner made the same way, then the checkpoint.
        let mut resumed = make();
        resumed.resume(&checkpoint).unwrap();
        assert_eq!(resumed.steps, 512);
        resumed.train_until(1024, |_| {});
        assert_eq!(resumed.net.parameters(), whole.net.parameters());
        // And once more from the resumed one. (The checkpoints' bytes may differ: burn
        // writes the optimizer's states in no fixed order. What they hold does not.)
        let mut again = make();
        again.resume(&resumed.checkpoint().unwrap()).unwrap();
        again.train_until(1536, |_| {});
        whole.train_until(1536, |_| {});
        assert_eq!(again.net.parameters(), whole.net.parameters());

        let mut other = make();
        assert!(other.resume(&checkpoint[..checkpoint.len() - 3]).is_err());
        let mut fewer = Ppo::new(
            PpoParams {
                envs: 2,
                ..small.clone()
            },
            1024,
            |_| Pendulum::default(),
            9,
        )
        .unwrap();
        let e = fewer.resume(&checkpoint).unwrap_err();
        assert!(e.contains("4 environments"), "{e}");
    }

    #[test]
    fn it_solves_pendulum_and_had_not_at_the_start() {
        // The check of NOTES: each seed's deterministic policy above −300 after about 200k
        // steps, and still below −900 at 16k steps (so it is the learning that got there).
        // One seed after another: burn's CPU backend runs trainings on parallel threads
        // far slower than in turn.
        let results: Vec<(f64, f64)> = (0..3u64)
            .map(|seed| {
                let mut ppo = learner(seed);
                let mut eval = Pendulum::default();
                ppo.train_until(16_384, |_| {});
                let early = ppo.evaluate(&mut eval, 10, 100 + seed);
                ppo.train_until(200_000, |_| {});
                (early, ppo.evaluate(&mut eval, 10, 100 + seed))
            })
            .collect();
        for (seed, (early, late)) in results.iter().enumerate() {
            assert!(*early < -900.0, "seed {seed}: {early} at 16k steps");
            assert!(*late > -300.0, "seed {seed}: {late} after 200k steps");
        }
    }
}
