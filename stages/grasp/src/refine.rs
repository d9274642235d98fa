//! `grasp.train`: PPO refines retrieved grasps, one policy per task conditioned on the
//! object (§II-C of the paper).
//!
//! An episode is one trial, so each is a one-decision problem with a binary reward:
//!
//! - **observation** (13 numbers): the palm's position relative to the object's centre in
//!   the object frame (×10, so a few centimetres is order 1) and its distance, the approach
//!   direction, and the contact force on each of the six phalanges once the retrieved grasp
//!   has closed on the unperturbed object (in units of 10 N, at most 1);
//! - **action** (11 numbers, tanh-bounded): the grasp point moved within ±`region_m` of the
//!   retrieved one (the paper's ±3 cm) and each of the 8 joint targets moved within
//!   ±`joint_range_rad` of the retrieved one — so the untrained policy, whose mean action is
//!   near 0, starts from the retrieved grasp;
//! - **reward**: 1 if the task's test succeeds on a perturbed trial, else 0.
//!
//! The policy is trained on the training objects' retrieved grasps and applied, by
//! `grasp.eval`, to held-out objects.

use std::sync::Arc;

use arrow_array::types::Float32Type;
use arrow_array::{Float64Array, ListArray, RecordBatch, StringArray, UInt32Array};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column, limits,
    list_column, list_values, report,
};
use volgrasp_ppo::{ActorCritic, Environment, Ppo, PpoParams, Step};

use crate::eval::{best_matches, objects_in, parts_by_object, task_part};
use crate::hand::{Joints, clamp_to_limits};
use crate::transfer::TransferParams;
use crate::trial::{Grasp, Scene, SimObject, Task, TrialParams, trial};

pub const OBSERVATION_SIZE: usize = 13;
pub const ACTION_SIZE: usize = 11;

/// How far a refinement may move a retrieved grasp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Reach {
    /// Half-width of the region the grasp point moves in, metres (default 0.03).
    pub region_m: f64,
    /// Largest change of a joint target, radians (default 0.5).
    pub joint_range_rad: f64,
}

impl Default for Reach {
    fn default() -> Self {
        Reach {
            region_m: 0.03,
            joint_range_rad: 0.5,
        }
    }
}

/// The observation of a retrieved grasp on an object (see the module doc).
pub fn observe(
    object: &SimObject,
    grasp: &Grasp,
    task: Task,
    params: &TrialParams,
) -> Result<Vec<f32>, String> {
    let still = TrialParams {
        perturb_yaw_deg: 0.0,
        perturb_m: 0.0,
        ..params.clone()
    };
    let (_, contacts, _, _) = Scene::new(object, grasp, task, &still, 0)?.grip();
    let c = object.centre();
    let relative = [0, 1, 2].map(|k| grasp.palm[k * 4 + 3] - c[k]);
    let distance = relative.iter().map(|x| x * x).sum::<f64>().sqrt();
    let approach = [grasp.palm[2], grasp.palm[6], grasp.palm[10]];
    let mut out: Vec<f32> = relative.iter().map(|x| (10.0 * x) as f32).collect();
    out.push((10.0 * distance) as f32);
    out.extend(approach.iter().map(|&x| x as f32));
    out.extend(
        contacts
            .per_phalanx
            .iter()
            .map(|f| (f / 10.0).min(1.0) as f32),
    );
    Ok(out)
}

/// The grasp an action makes of a retrieved one (see the module doc).
pub fn refined(retrieved: &Grasp, action: &[f32], reach: &Reach) -> Grasp {
    let squash = |k: usize| (action.get(k).copied().unwrap_or(0.0) as f64).tanh();
    let mut palm = retrieved.palm;
    for k in 0..3 {
        palm[k * 4 + 3] += reach.region_m * squash(k);
    }
    let joints: Joints =
        std::array::from_fn(|i| retrieved.joints[i] + reach.joint_range_rad * squash(3 + i));
    Grasp {
        palm,
        joints: clamp_to_limits(&joints),
    }
}

/// One retrieved grasp on one training object, ready to try.
struct Case {
    object: Arc<SimObject>,
    grasp: Grasp,
    observation: Vec<f32>,
}

/// The one-decision environment: a random training case per episode.
struct GraspEnvironment {
    cases: Arc<Vec<Case>>,
    task: Task,
    reach: Reach,
    trial: TrialParams,
    current: usize,
    seed: u64,
}

impl Environment for GraspEnvironment {
    fn observation_size(&self) -> usize {
        OBSERVATION_SIZE
    }

    fn action_size(&self) -> usize {
        ACTION_SIZE
    }

    fn reset(&mut self, rng: &mut ChaCha8Rng) -> Vec<f32> {
        self.current = rng.random_range(0..self.cases.len());
        self.seed = rng.random::<u64>();
        self.cases[self.current].observation.clone()
    }

    fn save(&self) -> Vec<u8> {
        [(self.current as u64).to_le_bytes(), self.seed.to_le_bytes()].concat()
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), String> {
        let bad = || {
            format!(
                "a grasp environment's state is 16 bytes, not {}",
                state.len()
            )
        };
        let word = |k: usize| -> Result<u64, String> {
            let bytes = state.get(8 * k..8 * k + 8).ok_or_else(bad)?;
            Ok(u64::from_le_bytes(bytes.try_into().map_err(|_| bad())?))
        };
        let current = word(0)? as usize;
        if current >= self.cases.len() {
            return Err(format!("case {current} of {}", self.cases.len()));
        }
        (self.current, self.seed) = (current, word(1)?);
        Ok(())
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let case = &self.cases[self.current];
        let grasp = refined(&case.grasp, action, &self.reach);
        // A refinement the simulation refuses (it cannot: the grasp is finite) scores 0.
        let success =
            trial(&case.object, &grasp, self.task, &self.trial, self.seed).is_ok_and(|o| o.success);
        Step {
            observation: case.observation.clone(),
            reward: success as u8 as f64,
            done: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineParams {
    /// Tasks to train a policy for (default all four).
    pub tasks: Vec<Task>,
    /// Training episodes (trials) per task (default 1000, as the paper).
    pub episodes: usize,
    /// Splits whose objects train the policies (default ["train"]).
    pub subset: Vec<String>,
    pub reach: Reach,
    /// PPO's settings (defaults for one-decision episodes: 8 × 16 episodes per update,
    /// minibatch 32, 4 epochs, step size 3e-4).
    pub ppo: PpoParams,
    /// The simulation and the tests.
    pub trial: TrialParams,
    /// How a knowledge-base grasp becomes an SDH grasp (standoff, press reach).
    pub transfer: TransferParams,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            tasks: Task::ALL.to_vec(),
            episodes: 1000,
            subset: vec!["train".into()],
            reach: Reach::default(),
            ppo: PpoParams {
                envs: 8,
                steps_per_env: 16,
                minibatch: 32,
                epochs: 4,
                learning_rate: 3e-4,
                ..PpoParams::default()
            },
            trial: TrialParams::default(),
            transfer: TransferParams::default(),
        }
    }
}

pub struct GraspTrain;

impl Stage for GraspTrain {
    type Params = RefineParams;
    const KIND: &'static str = "grasp.train";
    const RESOURCES: volgrasp_api::Resources = volgrasp_api::Resources::HEAVY;
    // 2: the transfer and the trial of grasp.eval version 2. 3: the policies' tanh is
    // computed as 2σ(2x) − 1 (other bytes, same function). 4 and 5: the trial of
    // grasp.eval versions 4 and 5.
    const VERSION: u32 = 5;
    const DOC: &'static str = "PPO refinement of retrieved grasps (the paper's §II-C): per task, a policy conditioned on the object moves the grasp point within ±3 cm and the Schunk hand's 8 joint targets, rewarded 1 when the trial on the true mesh succeeds; trained on the training split's objects.";
    const INPUTS: &'static [Slot] = &[
        Slot::new(
            "objects",
            "the true meshes of the objects (e.g. `kb.queries`)",
        ),
        Slot::new("parts", "their labelled parts (`kb.parts`)"),
        Slot::new(
            "matches",
            "a `retrieve` output on those objects: the grasps to refine",
        ),
        Slot::new("split", "a `split` table: objects in `subset` train"),
    ];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "policies",
            "task, observations, actions, hidden, region_m, joint_range_rad, parameters (the network's weights)",
        ),
        Slot::new(
            "log",
            "task, update, episodes, success (mean reward of the update's episodes)",
        ),
    ];

    fn validate(&self, p: &RefineParams) -> Result<(), ParamError> {
        if p.tasks.is_empty() {
            return Err(ParamError::new("tasks", "name at least one task"));
        }
        if p.episodes == 0 {
            return Err(ParamError::new("episodes", "needs at least one episode"));
        }
        limits::at_most("episodes", p.episodes, 10_000_000, "episodes")?;
        if !(p.reach.region_m >= 0.0 && p.reach.region_m <= 0.5) {
            return Err(ParamError::new(
                "reach",
                format!("region_m = {} is not in [0, 0.5] m", p.reach.region_m),
            ));
        }
        if !(p.reach.joint_range_rad >= 0.0 && p.reach.joint_range_rad <= 3.2) {
            return Err(ParamError::new(
                "reach",
                format!(
                    "joint_range_rad = {} is not in [0, 3.2]",
                    p.reach.joint_range_rad
                ),
            ));
        }
        p.ppo.check().map_err(|e| ParamError::new("ppo", e))?;
        p.transfer
            .check()
            .map_err(|e| ParamError::new("transfer", e))?;
        p.trial.check().map_err(|e| ParamError::new("trial", e))
    }

    fn report(
        &self,
        _: &RefineParams,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        let log = results.output("log")?;
        Ok(report::Exhibits {
            charts: vec![report::Chart {
                title: "PPO: mean success of each update's episodes, per task".into(),
                x_label: "update".into(),
                y_label: "success %".into(),
                style: report::ChartStyle::Lines,
                series: report::lines_by(&log, "update", "success", "task", 100.0)?,
                y_range: Some((0.0, 100.0)),
            }],
            pictures: Vec::new(),
        })
    }

    fn run(&self, p: &RefineParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let training = objects_in(inputs.get("split")?, &p.subset)?;
        let meshes = volgrasp_objects::read_meshes(inputs.get("objects")?)?;
        let parts = parts_by_object(inputs.get("parts")?)?;
        let best = best_matches(inputs.get("matches")?, &p.transfer, &p.trial)?;

        let mut rows = PolicyRows::default();
        let mut log = LogRows::default();
        let progress = ctx.progress("episodes", (p.episodes * p.tasks.len()) as u64);
        let checkpoint = ctx.checkpoints().map(|dir| dir.join("policies.json"));
        let mut finished = checkpoint
            .as_deref()
            .map(|path| read_finished(path, ctx))
            .unwrap_or_default();
        for &task in &p.tasks {
            if let Some(done) = finished.iter().find(|f| f.task == task.name()) {
                ctx.note(&format!(
                    "{}: trained before the interruption, resumed from its checkpoint",
                    task.name()
                ));
                for &(update, episodes, success) in &done.log {
                    log.push(task, update, episodes, success);
                }
                rows.push(task, p, done.parameters.clone());
                progress.advance(p.episodes as u64);
                continue;
            }
            let mut cases = Vec::new();
            for (id, _, mesh) in meshes.iter().filter(|(id, ..)| training.contains(id)) {
                let Some(grasp) = best.get(&(id.clone(), task)) else {
                    continue;
                };
                let Some(part) = task_part(&parts, id, task) else {
                    continue;
                };
                let object = Arc::new(
                    SimObject::new(id, mesh, part, p.trial.density_kg_m3)
                        .map_err(StageError::msg)?,
                );
                let observation =
                    observe(&object, grasp, task, &p.trial).map_err(StageError::msg)?;
                cases.push(Case {
                    object,
                    grasp: grasp.clone(),
                    observation,
                });
            }
            if cases.is_empty() {
                return Err(StageError::msg(format!(
                    "no training object (split {}) has a retrieved grasp for task `{}`: check `subset`, the split and that the matches cover these objects",
                    p.subset.join(", "),
                    task.name()
                )));
            }
            let cases = Arc::new(cases);
            let make = |_| GraspEnvironment {
                cases: cases.clone(),
                task,
                reach: p.reach,
                trial: p.trial.clone(),
                current: 0,
                seed: 0,
            };
            let seed = ctx.rng(&[b"ppo", task.name().as_bytes()]).random::<u64>();
            let fresh = || Ppo::new(p.ppo.clone(), p.episodes, &make, seed);
            let mut ppo = fresh().map_err(StageError::msg)?;
            // Within a task, a checkpoint after every update: the learner and the log so far.
            let partial = ctx
                .checkpoints()
                .map(|dir| dir.join(format!("ppo-{}.ckpt", task.name())));
            let resumed = partial.as_deref().filter(|path| path.exists()).map(|path| {
                let updates = read_partial(path, &mut ppo, ctx);
                if updates.is_none() {
                    // A resume that failed halfway may have changed the learner.
                    ppo = fresh().map_err(StageError::msg)?;
                }
                Ok::<_, StageError>(updates)
            });
            if let Some(updates) = resumed.transpose()?.flatten() {
                ctx.note(&format!(
                    "{}: resumed after update {} ({} episodes) from its checkpoint",
                    task.name(),
                    ppo.updates,
                    ppo.steps
                ));
                for (update, episodes, success) in updates {
                    log.push(task, update, episodes, success);
                }
            }
            let mut done = ppo.steps;
            progress.advance(done as u64);
            while ppo.steps < p.episodes {
                ctx.check_cancelled()?;
                ppo.train_until(ppo.steps + 1, |u| {
                    log.push(task, u.update, u.steps, u.mean_return.unwrap_or(0.0));
                });
                progress.advance((ppo.steps - done) as u64);
                done = ppo.steps;
                if let Some(path) = &partial {
                    write_partial(path, &ppo, &log.of(task))?;
                }
            }
            let first = log
                .success
                .iter()
                .zip(&log.task)
                .find(|(_, t)| **t == task.name())
                .map_or(0.0, |(s, _)| *s);
            ctx.note(&format!(
                "{}: {} training objects, success {:.0} % in the first update, {:.0} % in the last",
                task.name(),
                cases.len(),
                100.0 * first,
                100.0 * log.success.last().copied().unwrap_or(0.0)
            ));
            let parameters = ppo.net.parameters();
            rows.push(task, p, parameters.clone());
            finished.push(FinishedTask {
                task: task.name().to_string(),
                parameters,
                log: log.of(task),
            });
            if let Some(path) = &checkpoint {
                write_checked(
                    path,
                    &serde_json::to_vec(&finished).expect("policies serialize"),
                )?;
            }
            if let Some(path) = &partial {
                let _ = std::fs::remove_file(path);
            }
        }
        let summary = format!(
            "{} policies trained on {} objects",
            rows.task.len(),
            training.len()
        );
        Ok(Outputs::new()
            .with("policies", rows.table()?)
            .with("log", log.table()?)
            .summary(summary))
    }
}

/// One task's policy, kept in the stage's checkpoint folder once trained, so that an
/// interrupted `grasp.train` resumes at the next task; within a task, `ppo-TASK.ckpt`
/// keeps the learner after each update.
#[derive(Serialize, Deserialize)]
struct FinishedTask {
    task: String,
    parameters: Vec<f32>,
    /// (update, episodes, success) as in the `log` output.
    log: Vec<(usize, usize, f64)>,
}

fn read_finished(path: &std::path::Path, ctx: &Context) -> Vec<FinishedTask> {
    read_checked(path, ctx, |bytes| serde_json::from_slice(bytes).ok()).unwrap_or_default()
}

/// A task's learner and its log so far, from `path`, into `ppo`; `None` (and a fresh
/// start) when there is none or it does not fit.
fn read_partial<E: Environment>(
    path: &std::path::Path,
    ppo: &mut Ppo<E>,
    ctx: &Context,
) -> Option<Vec<(usize, usize, f64)>> {
    read_checked(path, ctx, |bytes| {
        let (len, rest) = bytes.split_at_checked(8)?;
        let len = u64::from_le_bytes(len.try_into().ok()?) as usize;
        let (learner, log) = rest.split_at_checked(len)?;
        let log = serde_json::from_slice(log).ok()?;
        ppo.resume(learner).ok().map(|()| log)
    })
}

fn write_partial<E: Environment>(
    path: &std::path::Path,
    ppo: &Ppo<E>,
    log: &[(usize, usize, f64)],
) -> Result<(), StageError> {
    let learner = ppo.checkpoint().map_err(StageError::msg)?;
    let mut bytes = (learner.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&learner);
    bytes.extend(serde_json::to_vec(log).expect("the log serializes"));
    write_checked(path, &bytes)
}

/// What `parse` makes of the checkpoint at `path`. Its last 32 bytes are the blake3 hash of
/// the rest: a torn or damaged file is noticed, said, and the training starts over.
fn read_checked<T>(
    path: &std::path::Path,
    ctx: &Context,
    parse: impl FnOnce(&[u8]) -> Option<T>,
) -> Option<T> {
    let bytes = std::fs::read(path).ok()?;
    let read = bytes
        .split_at_checked(bytes.len().saturating_sub(32))
        .filter(|(content, hash)| blake3::hash(content).as_bytes() == *hash)
        .and_then(|(content, _)| parse(content));
    if read.is_none() {
        ctx.warn(&format!(
            "checkpoint {} is damaged or does not fit this training; training starts over",
            path.display()
        ));
    }
    read
}

/// Writes `content` and its hash to `path`, atomically.
fn write_checked(path: &std::path::Path, content: &[u8]) -> Result<(), StageError> {
    let mut bytes = content.to_vec();
    bytes.extend_from_slice(blake3::hash(content).as_bytes());
    let io = |e: std::io::Error| {
        StageError::msg(format!("cannot write checkpoint {}: {e}", path.display()))
    };
    std::fs::create_dir_all(path.parent().expect("a checkpoint folder")).map_err(io)?;
    let temp = path.with_extension("tmp");
    std::fs::write(&temp, &bytes).map_err(io)?;
    std::fs::rename(&temp, path).map_err(io)
}

#[derive(Default)]
struct PolicyRows {
    task: Vec<&'static str>,
    hidden: Vec<u32>,
    region: Vec<f64>,
    joint_range: Vec<f64>,
    parameters: Vec<Vec<f32>>,
}

impl PolicyRows {
    fn push(&mut self, task: Task, p: &RefineParams, parameters: Vec<f32>) {
        self.task.push(task.name());
        self.hidden.push(p.ppo.hidden as u32);
        self.region.push(p.reach.region_m);
        self.joint_range.push(p.reach.joint_range_rad);
        self.parameters.push(parameters);
    }

    fn table(self) -> Result<RecordBatch, StageError> {
        let n = self.task.len();
        TableBuilder::new()
            .column("task", StringArray::from(self.task))
            .column(
                "observations",
                UInt32Array::from(vec![OBSERVATION_SIZE as u32; n]),
            )
            .column("actions", UInt32Array::from(vec![ACTION_SIZE as u32; n]))
            .column("hidden", UInt32Array::from(self.hidden))
            .column("region_m", Float64Array::from(self.region))
            .column("joint_range_rad", Float64Array::from(self.joint_range))
            .column("parameters", list_column::<Float32Type>(&self.parameters))
            .build()
    }
}

#[derive(Default)]
struct LogRows {
    task: Vec<&'static str>,
    update: Vec<u32>,
    episodes: Vec<u32>,
    success: Vec<f64>,
}

impl LogRows {
    fn push(&mut self, task: Task, update: usize, episodes: usize, success: f64) {
        self.task.push(task.name());
        self.update.push(update as u32);
        self.episodes.push(episodes as u32);
        self.success.push(success);
    }

    /// The rows of `task`: (update, episodes, success).
    fn of(&self, task: Task) -> Vec<(usize, usize, f64)> {
        (self.task.iter().enumerate())
            .filter(|(_, t)| **t == task.name())
            .map(|(i, _)| {
                let (update, episodes) = (self.update[i] as usize, self.episodes[i] as usize);
                (update, episodes, self.success[i])
            })
            .collect()
    }

    fn table(self) -> Result<RecordBatch, StageError> {
        TableBuilder::new()
            .column("task", StringArray::from(self.task))
            .column("update", UInt32Array::from(self.update))
            .column("episodes", UInt32Array::from(self.episodes))
            .column("success", Float64Array::from(self.success))
            .build()
    }
}

/// A trained policy per task, read back from a `policies` table.
pub struct Policies {
    by_task: Vec<(Task, ActorCritic, Reach)>,
}

impl Policies {
    pub fn read(table: &RecordBatch) -> Result<Policies, StageError> {
        let tasks = column::<StringArray>(table, "task")?;
        let hidden = column::<UInt32Array>(table, "hidden")?;
        let region = column::<Float64Array>(table, "region_m")?;
        let joint = column::<Float64Array>(table, "joint_range_rad")?;
        let params = column::<ListArray>(table, "parameters")?;
        let mut by_task = Vec::new();
        for r in 0..table.num_rows() {
            let task = Task::from_name(tasks.value(r)).ok_or_else(|| {
                StageError::msg(format!("policies: unknown task `{}`", tasks.value(r)))
            })?;
            let net = ActorCritic::from_parameters(
                OBSERVATION_SIZE,
                ACTION_SIZE,
                hidden.value(r) as usize,
                list_values::<Float32Type>(params, r)?,
            )
            .map_err(|e| StageError::msg(format!("policy for `{}`: {e}", task.name())))?;
            let reach = Reach {
                region_m: region.value(r),
                joint_range_rad: joint.value(r),
            };
            by_task.push((task, net, reach));
        }
        Ok(Policies { by_task })
    }

    /// The refined grasp for `task`, if a policy for it exists.
    pub fn refine(
        &self,
        task: Task,
        object: &SimObject,
        grasp: &Grasp,
        params: &TrialParams,
    ) -> Result<Option<Grasp>, String> {
        let Some((_, net, reach)) = self.by_task.iter().find(|(t, ..)| *t == task) else {
            return Ok(None);
        };
        let observation = observe(object, grasp, task, params)?;
        Ok(Some(refined(grasp, &net.act(&observation), reach)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_zero_action_keeps_the_retrieved_grasp_and_actions_stay_in_reach() {
        let retrieved = Grasp {
            palm: [
                1.0, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0,
            ],
            joints: [0.5; 8],
        };
        let reach = Reach::default();
        assert_eq!(refined(&retrieved, &[0.0; ACTION_SIZE], &reach), retrieved);
        let far = refined(&retrieved, &[100.0; ACTION_SIZE], &reach);
        assert!(
            (far.palm[3] - 0.13).abs() < 1e-9 && (far.joints[1] - 1.0).abs() < 1e-9,
            "{far:?}"
        );
    }
}
