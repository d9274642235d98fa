//! `grasp.eval`: grasp success per task and method, with 95 % Wilson intervals.
//!
//! For every held-out object and every task it affords (lift: every object; the others:
//! objects with a part labelled for the task), each method's grasp is tried `trials` times
//! on the true mesh. A method is one `retrieve` output (its rank-1 match per object and
//! task, transferred to the SDH), named by `methods` in order; `random = true` adds the
//! floor, a random grasp within ±3 cm of the first method's with random joints. Trial k
//! of an object and task has the same perturbation for every method, so methods are
//! compared on the same draws, and on the same objects: an (object, task) that some method
//! has no grasp for is left out of all of them, with a warning naming it.

use std::collections::BTreeMap;

use arrow_array::types::Float64Type;
use arrow_array::{BooleanArray, Float64Array, ListArray, StringArray, UInt32Array};
use rand::RngExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use volgrasp_api::{
    Context, Headline, Inputs, Outputs, ParamError, Slot, Stage, StageError, TableBuilder, column,
    limits, list_column, list_values, report,
};

use crate::refine::Policies;
use crate::transfer::{TransferParams, from_knowledge_base, random_near};
use crate::trial::{Grasp, Outcome, SimObject, Task, TrialParams, trial};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalParams {
    /// A name for each `matches` table, in order (e.g. ["ground_truth", "partial_views",
    /// "reconstruction"]).
    pub methods: Vec<String>,
    /// Trials per object, task and method (default 100, as the paper).
    pub trials: usize,
    /// Tasks to score (default all four).
    pub tasks: Vec<Task>,
    /// With a `split`: the splits whose objects are scored (default ["test"]).
    pub subset: Vec<String>,
    /// Add the random floor (default true).
    pub random: bool,
    /// With `policies`: the method whose grasps the policies refine (default the first);
    /// the refined grasps are scored as method `<method>+ppo`.
    pub refine: Option<String>,
    /// Half-width of the random grasp's region in metres (default 0.03, the paper's ±3 cm).
    pub random_region_m: f64,
    /// How a knowledge-base grasp becomes an SDH grasp (standoff, press reach).
    pub transfer: TransferParams,
    /// The simulation and the tests (see the README's grasp trial section).
    pub trial: TrialParams,
}

impl Default for EvalParams {
    fn default() -> Self {
        EvalParams {
            methods: Vec::new(),
            trials: 100,
            tasks: Task::ALL.to_vec(),
            subset: vec!["test".into()],
            random: true,
            refine: None,
            random_region_m: 0.03,
            transfer: TransferParams::default(),
            trial: TrialParams::default(),
        }
    }
}

pub struct GraspEval;

/// One (object, task, method) to try, with its grasp.
struct Job {
    object: usize,
    task: Task,
    method: String,
    grasp: Grasp,
}

/// The 95 % Wilson score interval of `successes` in `n`.
pub fn wilson(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p, z) = (n as f64, successes as f64 / n as f64, 1.959_963_984_540_054);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z / (1.0 + z * z / n) * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The labelled parts of each object: object id → [(task, points)].
pub(crate) fn parts_by_object(
    table: &arrow_array::RecordBatch,
) -> Result<BTreeMap<String, Vec<(Task, Vec<[f64; 3]>)>>, StageError> {
    let ids = column::<StringArray>(table, "object_id")?;
    let affordances = column::<StringArray>(table, "affordance")?;
    let points = column::<ListArray>(table, "points")?;
    let mut out: BTreeMap<String, Vec<(Task, Vec<[f64; 3]>)>> = BTreeMap::new();
    for r in 0..table.num_rows() {
        let Some(task) =
            volgrasp_affordance::task_of(affordances.value(r)).and_then(Task::from_name)
        else {
            continue;
        };
        let cloud = list_values::<Float64Type>(points, r)?
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        out.entry(ids.value(r).to_string())
            .or_default()
            .push((task, cloud));
    }
    Ok(out)
}

/// The part a trial of `task` must touch on object `id`: none for lift (any grip lifts),
/// and `None` when the object has no part labelled for the task (it does not afford it).
pub(crate) fn task_part(
    parts: &BTreeMap<String, Vec<(Task, Vec<[f64; 3]>)>>,
    id: &str,
    task: Task,
) -> Option<Vec<[f64; 3]>> {
    if task == Task::Lift {
        return Some(Vec::new());
    }
    let (_, points) = parts.get(id)?.iter().find(|(t, _)| *t == task)?;
    Some(points.clone())
}

/// The objects of a `split` table whose split is one of `subset`.
pub(crate) fn objects_in(
    split: &arrow_array::RecordBatch,
    subset: &[String],
) -> Result<std::collections::BTreeSet<String>, StageError> {
    let ids = column::<StringArray>(split, "object_id")?;
    let names = column::<StringArray>(split, "split")?;
    Ok((0..split.num_rows())
        .filter(|&r| subset.iter().any(|s| s == names.value(r)))
        .map(|r| ids.value(r).to_string())
        .collect())
}

/// The rank-1 grasp of each (object, task) in a `matches` table.
pub(crate) fn best_matches(
    table: &arrow_array::RecordBatch,
    transfer: &TransferParams,
    trial: &TrialParams,
) -> Result<BTreeMap<(String, Task), Grasp>, StageError> {
    let ids = column::<StringArray>(table, "query_id")?;
    let tasks = column::<StringArray>(table, "task")?;
    let ranks = column::<UInt32Array>(table, "rank")?;
    let palms = column::<ListArray>(table, "palm")?;
    let dofs = column::<ListArray>(table, "dofs")?;
    let mut out = BTreeMap::new();
    for r in 0..table.num_rows() {
        let Some(task) = Task::from_name(tasks.value(r)) else {
            continue;
        };
        if ranks.value(r) != 1 {
            continue;
        }
        let palm = list_values::<Float64Type>(palms, r)?;
        let dofs = list_values::<Float64Type>(dofs, r)?;
        let grasp = from_knowledge_base(palm, dofs, task, transfer, trial)
            .ok_or_else(|| {
                StageError::msg(format!(
                    "the match for `{}` ({}) has a palm pose or joint values that are not 16 finite numbers",
                    ids.value(r),
                    tasks.value(r)
                ))
            })?;
        out.insert((ids.value(r).to_string(), task), grasp);
    }
    Ok(out)
}

impl Stage for GraspEval {
    type Params = EvalParams;
    const KIND: &'static str = "grasp.eval";
    const RESOURCES: volgrasp_api::Resources = volgrasp_api::Resources::HEAVY;
    // 2: the SDH stands back from the human palm, presses with a straight finger, and
    // closes until its fingers touch. 3: the policies' tanh is computed as 2σ(2x) − 1.
    // 4: the palm reaches on until the hand touches the object (`guarded_reach_m`).
    // 5: a grasp from above is a pinch.
    const VERSION: u32 = 5;
    const DOC: &'static str = "Grasp success per task and method with 95 % Wilson intervals: each method's rank-1 retrieved grasp (transferred to the Schunk hand), and a random floor, tried `trials` times on every held-out object's true mesh in a rapier3d simulation.";
    const INPUTS: &'static [Slot] = &[
        Slot::new(
            "objects",
            "the true meshes of the objects to grasp (e.g. `kb.queries`)",
        ),
        Slot::new("parts", "their labelled parts (`kb.parts`)"),
        Slot::many(
            "matches",
            "one `retrieve` output per method, in the order of `methods`",
        ),
        Slot::many(
            "split",
            "at most one `split` table: only objects in `subset` are scored (all without one)",
        ),
        Slot::many(
            "policies",
            "at most one `grasp.train` output, whose policies refine the grasps of method `refine`",
        ),
    ];
    const HEADLINES: &'static [Headline] = &[Headline {
        output: "success",
        only: &[],
        by: &["task", "method"],
        value: "rate",
    }];
    const OUTPUTS: &'static [Slot] = &[
        Slot::new(
            "success",
            "task (`all` pools them), method, objects, trials, successes, rate, ci_low, ci_high (95 % Wilson)",
        ),
        Slot::new(
            "trials",
            "object_id, category, task, method, trial, success, reason, slip_m, press_force_n",
        ),
        Slot::new(
            "grasps",
            "object_id, task, method, palm (4x4 row-major, object frame, m), joints (the 8 SDH joints in URDF order, rad): the grasp each method tried (`volgrasp export` writes one for a robot)",
        ),
    ];

    fn validate(&self, p: &EvalParams) -> Result<(), ParamError> {
        if p.methods.is_empty() {
            return Err(ParamError::new(
                "methods",
                "name each `matches` table, e.g. methods = [\"ground_truth\"]",
            ));
        }
        if let Some(m) = p
            .methods
            .iter()
            .find(|m| m.is_empty() || m.as_str() == "random")
        {
            return Err(ParamError::new(
                "methods",
                format!("`{m}` cannot name a method (`random` is the floor's name)"),
            ));
        }
        if p.trials == 0 {
            return Err(ParamError::new("trials", "needs at least one trial"));
        }
        limits::at_most("trials", p.trials, 100_000, "trials")?;
        if p.tasks.is_empty() {
            return Err(ParamError::new("tasks", "name at least one task"));
        }
        if !(p.random_region_m >= 0.0 && p.random_region_m <= 1.0) {
            return Err(ParamError::new(
                "random_region_m",
                format!("{} is not a distance in [0, 1] m", p.random_region_m),
            ));
        }
        if let Some(r) = &p.refine
            && !p.methods.contains(r)
        {
            return Err(ParamError::new(
                "refine",
                format!("`{r}` is not one of `methods` ({})", p.methods.join(", ")),
            ));
        }
        p.transfer
            .check()
            .map_err(|e| ParamError::new("transfer", e))?;
        p.trial.check().map_err(|e| ParamError::new("trial", e))
    }

    fn report(
        &self,
        _: &EvalParams,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        let success = results.output("success")?;
        let tasks = column::<StringArray>(&success, "task")?;
        let methods = column::<StringArray>(&success, "method")?;
        let [rate, low, high] = ["rate", "ci_low", "ci_high"].map(|c| report::numbers(&success, c));
        let (rate, low, high) = (rate?, low?, high?);
        let mut series: Vec<report::Series> = Vec::new();
        for r in 0..success.num_rows() {
            let point = report::Point::bar(tasks.value(r), 100.0 * rate[r])
                .within(100.0 * low[r], 100.0 * high[r]);
            match series.iter_mut().find(|s| s.name == methods.value(r)) {
                Some(s) => s.points.push(point),
                None => series.push(report::Series::new(methods.value(r), vec![point])),
            }
        }
        Ok(report::Exhibits {
            charts: vec![report::Chart {
                title: "Grasp success per task and method (95 % Wilson intervals)".into(),
                x_label: "task".into(),
                y_label: "success %".into(),
                style: report::ChartStyle::Bars,
                series,
                y_range: Some((0.0, 100.0)),
            }],
            pictures: Vec::new(),
        })
    }

    fn run(&self, p: &EvalParams, inputs: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let matches = inputs.get_all("matches");
        if matches.len() != p.methods.len() {
            return Err(StageError::msg(format!(
                "`methods` names {} methods but `matches` has {} tables",
                p.methods.len(),
                matches.len()
            )));
        }
        let policies = inputs
            .optional("policies")?
            .map(Policies::read)
            .transpose()?;
        let refined_method = p.refine.clone().unwrap_or_else(|| p.methods[0].clone());
        let mut meshes = volgrasp_objects::read_meshes(inputs.get("objects")?)?;
        if let Some(split) = inputs.optional("split")? {
            let scored = objects_in(split, &p.subset)?;
            meshes.retain(|(id, ..)| scored.contains(id));
        }
        let parts = parts_by_object(inputs.get("parts")?)?;
        let best: Vec<BTreeMap<(String, Task), Grasp>> = matches
            .iter()
            .map(|m| best_matches(m, &p.transfer, &p.trial))
            .collect::<Result<_, _>>()?;

        // Which tasks each object affords, and its simulation model per task (the part
        // the test must touch differs by task).
        let mut jobs: Vec<Job> = Vec::new();
        let mut models: Vec<(usize, Task, SimObject)> = Vec::new();
        let mut left_out = Vec::new();
        for (k, (id, _, mesh)) in meshes.iter().enumerate() {
            let decomposed = SimObject::new(id, mesh, Vec::new(), p.trial.density_kg_m3)
                .map_err(StageError::msg)?;
            for &task in &p.tasks {
                let Some(points) = task_part(&parts, id, task) else {
                    continue; // the object does not afford the task
                };
                // Methods are compared on the same objects: an object that one method has
                // no grasp for (its query grid was empty, say) is left out of every method.
                let grasps: Vec<Option<&Grasp>> = best
                    .iter()
                    .map(|table| table.get(&(id.clone(), task)))
                    .collect();
                let missing: Vec<&str> = p
                    .methods
                    .iter()
                    .zip(&grasps)
                    .filter(|(_, g)| g.is_none())
                    .map(|(m, _)| m.as_str())
                    .collect();
                if !missing.is_empty() {
                    left_out.push(format!(
                        "{id} ({}: no match from {})",
                        task.name(),
                        missing.join(", ")
                    ));
                    continue;
                }
                let first = jobs.len();
                for (method, grasp) in p.methods.iter().zip(grasps.into_iter().flatten()) {
                    jobs.push(Job {
                        object: k,
                        task,
                        method: method.clone(),
                        grasp: grasp.clone(),
                    });
                }
                let model = decomposed.with_part(points).map_err(StageError::msg)?;
                if let Some(policies) = &policies {
                    let at = p
                        .methods
                        .iter()
                        .position(|m| *m == refined_method)
                        .unwrap_or(0);
                    let base = &jobs[first + at].grasp;
                    if let Some(grasp) = policies
                        .refine(task, &model, base, &p.trial)
                        .map_err(StageError::msg)?
                    {
                        jobs.push(Job {
                            object: k,
                            task,
                            method: format!("{refined_method}+ppo"),
                            grasp,
                        });
                    }
                }
                if p.random {
                    let mut rng = ctx.rng(&[b"random", id.as_bytes(), task.name().as_bytes()]);
                    let grasp = random_near(&jobs[first].grasp, p.random_region_m, &mut rng);
                    jobs.push(Job {
                        object: k,
                        task,
                        method: "random".into(),
                        grasp,
                    });
                }
                models.push((k, task, model));
            }
        }
        if jobs.is_empty() {
            return Err(StageError::msg(
                "no object has a retrieved grasp for any of the tasks: check that `matches` come from `retrieve` stages on these objects",
            ));
        }
        if !left_out.is_empty() {
            ctx.warn(&format!(
                "{} object-task pairs are left out of every method, since some method has no grasp for them: {}",
                left_out.len(),
                left_out.join("; ")
            ));
        }

        let progress = ctx.progress("trials", (jobs.len() * p.trials) as u64);
        let outcomes: Vec<Vec<Outcome>> = jobs
            .par_iter()
            .map(|job| {
                let model = &models
                    .iter()
                    .find(|(k, t, _)| *k == job.object && *t == job.task)
                    .expect("a model per job")
                    .2;
                let id = &meshes[job.object].0;
                (0..p.trials)
                    .map(|n| {
                        ctx.check_cancelled()?;
                        // The same draw for every method: seeded by object, task and trial.
                        let seed = ctx
                            .rng(&[
                                id.as_bytes(),
                                job.task.name().as_bytes(),
                                &(n as u64).to_le_bytes(),
                            ])
                            .random::<u64>();
                        let outcome =
                            trial(model, &job.grasp, job.task, &p.trial, seed).map_err(|e| {
                                StageError::msg(format!(
                                    "object `{id}`, {}, {}: {e}",
                                    job.task.name(),
                                    job.method
                                ))
                            })?;
                        progress.advance(1);
                        Ok(outcome)
                    })
                    .collect::<Result<Vec<_>, StageError>>()
            })
            .collect::<Result<_, _>>()?;

        let mut trials = TrialRows::default();
        // (task, method) → (objects, trials, successes); `all` pools the tasks.
        let mut pooled: BTreeMap<(String, String), (usize, usize, usize)> = BTreeMap::new();
        for (job, outcomes) in jobs.iter().zip(&outcomes) {
            let (id, category, _) = &meshes[job.object];
            let wins = outcomes.iter().filter(|o| o.success).count();
            for task in [job.task.name(), "all"] {
                let e = pooled
                    .entry((task.to_string(), job.method.to_string()))
                    .or_default();
                e.0 += 1;
                e.1 += outcomes.len();
                e.2 += wins;
            }
            for (n, o) in outcomes.iter().enumerate() {
                trials.push(id, category, job, n, o);
            }
        }
        // The methods in their order, each refined one after its base, the floor last.
        let order = |m: &str| match m {
            "random" => usize::MAX,
            m => {
                let base = m.strip_suffix("+ppo").unwrap_or(m);
                let at = p.methods.iter().position(|x| x == base).unwrap_or(0);
                2 * at + m.ends_with("+ppo") as usize
            }
        };
        let task_order = |t: &str| {
            Task::from_name(t).map_or(usize::MAX, |t| {
                Task::ALL.iter().position(|x| *x == t).unwrap_or(0)
            })
        };
        let mut rows: Vec<_> = pooled.into_iter().collect();
        rows.sort_by_key(|((t, m), _)| (task_order(t), order(m)));
        let mut outputs = Outputs::new();
        for ((task, method), (_, n, wins)) in &rows {
            let (lo, hi) = wilson(*wins, *n);
            outputs = outputs.summary(format!(
                "{task:<13} {method:<18} {:5.1} % [{:.1}, {:.1}] ({wins}/{n})",
                100.0 * *wins as f64 / *n as f64,
                100.0 * lo,
                100.0 * hi
            ));
        }
        let success = TableBuilder::new()
            .column(
                "task",
                StringArray::from_iter_values(rows.iter().map(|r| &r.0.0)),
            )
            .column(
                "method",
                StringArray::from_iter_values(rows.iter().map(|r| &r.0.1)),
            )
            .column(
                "objects",
                UInt32Array::from_iter_values(rows.iter().map(|r| r.1.0 as u32)),
            )
            .column(
                "trials",
                UInt32Array::from_iter_values(rows.iter().map(|r| r.1.1 as u32)),
            )
            .column(
                "successes",
                UInt32Array::from_iter_values(rows.iter().map(|r| r.1.2 as u32)),
            )
            .column(
                "rate",
                Float64Array::from_iter_values(rows.iter().map(|r| r.1.2 as f64 / r.1.1 as f64)),
            )
            .column(
                "ci_low",
                Float64Array::from_iter_values(rows.iter().map(|r| wilson(r.1.2, r.1.1).0)),
            )
            .column(
                "ci_high",
                Float64Array::from_iter_values(rows.iter().map(|r| wilson(r.1.2, r.1.1).1)),
            )
            .build()?;
        let grasps = TableBuilder::new()
            .column(
                "object_id",
                StringArray::from_iter_values(jobs.iter().map(|j| &meshes[j.object].0)),
            )
            .column(
                "task",
                StringArray::from_iter_values(jobs.iter().map(|j| j.task.name())),
            )
            .column(
                "method",
                StringArray::from_iter_values(jobs.iter().map(|j| &j.method)),
            )
            .column(
                "palm",
                list_column::<Float64Type>(
                    &jobs
                        .iter()
                        .map(|j| j.grasp.palm.to_vec())
                        .collect::<Vec<_>>(),
                ),
            )
            .column(
                "joints",
                list_column::<Float64Type>(
                    &jobs
                        .iter()
                        .map(|j| j.grasp.joints.to_vec())
                        .collect::<Vec<_>>(),
                ),
            )
            .build()?;
        Ok(outputs
            .with("grasps", grasps)
            .with("success", success)
            .with("trials", trials.table()?))
    }
}

#[derive(Default)]
struct TrialRows {
    object: Vec<String>,
    category: Vec<String>,
    task: Vec<&'static str>,
    method: Vec<String>,
    trial: Vec<u32>,
    success: Vec<bool>,
    reason: Vec<String>,
    slip: Vec<f64>,
    press: Vec<f64>,
}

impl TrialRows {
    fn push(&mut self, id: &str, category: &str, job: &Job, n: usize, o: &Outcome) {
        self.object.push(id.to_string());
        self.category.push(category.to_string());
        self.task.push(job.task.name());
        self.method.push(job.method.to_string());
        self.trial.push(n as u32);
        self.success.push(o.success);
        self.reason.push(o.reason.clone());
        self.slip.push(o.slip_m);
        self.press.push(o.press_force_n);
    }

    fn table(self) -> Result<arrow_array::RecordBatch, StageError> {
        TableBuilder::new()
            .column("object_id", StringArray::from(self.object))
            .column("category", StringArray::from(self.category))
            .column("task", StringArray::from(self.task))
            .column("method", StringArray::from(self.method))
            .column("trial", UInt32Array::from(self.trial))
            .column("success", BooleanArray::from(self.success))
            .column("reason", StringArray::from(self.reason))
            .column("slip_m", Float64Array::from(self.slip))
            .column("press_force_n", Float64Array::from(self.press))
            .build()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_intervals_match_the_textbook() {
        // 8 of 10: the classic example, 0.490 to 0.943.
        let (lo, hi) = wilson(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0, 20);
        assert_eq!(lo, 0.0);
        assert!((hi - 0.1611).abs() < 1e-3, "{hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }
}
