//! Running a plan: cache keys, the scheduler (independent stages in parallel, fresh ones
//! skipped), verification of inputs on read, and `status` (what would run, and why).

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

use serde::Serialize;
use volgrasp_api::{Inputs, StageError};

use crate::cache::{Cache, CacheError, InputRef, Manifest, OnRemote, RunRecord};
use crate::executor::{Computed, Executor, Work};
use crate::pipeline::{Plan, PlannedStage};
use crate::progress::Reporter;

/// Everything a stage's cache key is made of.
#[derive(Debug, Clone, Serialize)]
pub struct KeyParts {
    pub kind: String,
    pub version: u32,
    pub params: serde_json::Value,
    pub seed: u64,
    /// slot → content hash of the table it receives
    pub inputs: BTreeMap<String, String>,
    pub external: Option<String>,
    /// The compute backend, for stages whose bytes depend on it (absent otherwise, so the
    /// keys of every other stage are what they were).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
}

impl KeyParts {
    pub fn key(&self) -> String {
        let canonical = serde_json::to_vec(self).expect("key parts serialize");
        blake3::hash(&canonical).to_hex().to_string()
    }

    /// Why a stage with these parts differs from `old` (its last recorded execution).
    pub fn changes_since(&self, old: &Manifest) -> Vec<String> {
        let mut reasons = Vec::new();
        if old.kind != self.kind {
            reasons.push(format!(
                "kind changed from `{}` to `{}`",
                old.kind, self.kind
            ));
        } else if old.version != self.version {
            reasons.push(format!(
                "code version of `{}` changed from {} to {}",
                self.kind, old.version, self.version
            ));
        }
        if old.seed != self.seed {
            reasons.push(format!("seed changed from {} to {}", old.seed, self.seed));
        }
        reasons.extend(param_changes(&old.params, &self.params));
        for (slot, hash) in &self.inputs {
            match old.inputs.get(slot) {
                Some(o) if &o.hash == hash => {}
                Some(o) => reasons.push(format!(
                    "input `{slot}` changed (content {} → {})",
                    &o.hash[..8],
                    &hash[..8]
                )),
                None => reasons.push(format!("input `{slot}` is new")),
            }
        }
        if old.external != self.external {
            reasons.push("external files changed".into());
        }
        if old.backend != self.backend {
            reasons.push(format!(
                "compute backend changed from {} to {}",
                old.backend.as_deref().unwrap_or("none"),
                self.backend.as_deref().unwrap_or("none")
            ));
        }
        reasons
    }
}

fn param_changes(old: &serde_json::Value, new: &serde_json::Value) -> Vec<String> {
    let (Some(old), Some(new)) = (old.as_object(), new.as_object()) else {
        return Vec::new();
    };
    let mut changes = Vec::new();
    for (k, v) in new {
        match old.get(k) {
            Some(o) if o == v => {}
            Some(o) => changes.push(format!(
                "param `{k}` changed from {} to {}",
                crate::pipeline::shown(o),
                crate::pipeline::shown(v)
            )),
            None => changes.push(format!(
                "param `{k}` is new ({})",
                crate::pipeline::shown(v)
            )),
        }
    }
    for k in old.keys().filter(|k| !new.contains_key(*k)) {
        changes.push(format!("param `{k}` was removed"));
    }
    changes
}

/// blake3 over the paths (relative to the pipeline folder) and content hashes of the files
/// a stage declares it reads; the content hashes come from the cache's stat-keyed memo.
pub fn external_hash(
    plan: &Plan,
    stage: &PlannedStage,
    cache: &Cache,
) -> Result<Option<String>, String> {
    let files: Vec<PathBuf> = stage
        .stage
        .external_files(&stage.params, &plan.base_dir)
        .map_err(|e| e.to_string())?;
    if files.is_empty() {
        return Ok(None);
    }
    let mut hasher = blake3::Hasher::new();
    for f in &files {
        let name = f
            .strip_prefix(&plan.base_dir)
            .unwrap_or(f)
            .to_string_lossy()
            .into_owned();
        let content = cache
            .hash_file(f)
            .map_err(|e| format!("{}: {e}", f.display()))?;
        hasher.update(&(name.len() as u64).to_le_bytes());
        hasher.update(name.as_bytes());
        hasher.update(content.as_bytes());
    }
    Ok(Some(hasher.finalize().to_hex().to_string()))
}

/// One stage's line in a run or status report (the `--json` shape).
#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub name: String,
    pub kind: String,
    pub key: Option<String>,
    pub state: State,
    pub reasons: Vec<String>,
    pub seconds: f64,
    #[serde(skip)]
    pub summary: Vec<String>,
}

impl StageReport {
    /// The line of a stage that has `manifest`'s outputs (and its seconds).
    fn of(
        stage: &PlannedStage,
        key: &str,
        state: State,
        manifest: &Manifest,
        reasons: Vec<String>,
    ) -> Self {
        StageReport {
            name: stage.name.clone(),
            kind: stage.kind.clone(),
            key: Some(key.to_string()),
            state,
            reasons,
            seconds: manifest.seconds,
            summary: manifest.summary.clone(),
        }
    }
}

/// Where a stage stands: after a run, `Executed` or `Cached` (`Failed` or `Skipped` when
/// the run stopped); from `status`, `Fresh` or `Stale`. Written in lower case in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    Executed,
    Cached,
    /// On the remote cache (`--remote`) only: a run takes it from there instead of
    /// computing it (and then reports this state for it).
    Remote,
    Fresh,
    Stale,
    Failed,
    Skipped,
}

impl State {
    pub fn as_str(self) -> &'static str {
        match self {
            State::Executed => "executed",
            State::Cached => "cached",
            State::Remote => "remote",
            State::Fresh => "fresh",
            State::Stale => "stale",
            State::Failed => "failed",
            State::Skipped => "skipped",
        }
    }

    /// Whether the stage's results are in the cache for this plan.
    pub fn has_results(self) -> bool {
        matches!(
            self,
            State::Executed | State::Cached | State::Remote | State::Fresh
        )
    }
}

impl std::fmt::Display for State {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub pipeline: String,
    pub variant: String,
    pub stages: Vec<StageReport>,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("stage `{stage}` failed: {message}")]
    Stage {
        stage: String,
        message: String,
        report: Report,
    },
    #[error("interrupted: {finished} finished stages are cached; run again to resume")]
    Cancelled { finished: usize, report: Report },
    #[error(transparent)]
    Cache(#[from] CacheError),
}

enum Outcome {
    Done(Box<Manifest>, StageReport),
    CorruptInput {
        upstream: usize,
        message: String,
    },
    Failed(String),
    /// The stage itself stopped (cancelled or failed) after its key was known: its
    /// checkpoints may let the next run resume it.
    Interrupted {
        key: String,
        error: StageError,
    },
}

/// The name each input has in keys and manifests: its slot, or `slot[i]` for the i-th
/// table of a slot that takes many.
fn input_labels(stage: &PlannedStage) -> Vec<String> {
    stage
        .inputs
        .iter()
        .enumerate()
        .map(|(n, (slot, ..))| {
            let many = stage
                .stage
                .inputs()
                .iter()
                .any(|s| s.name == slot && s.many);
            let position = stage.inputs[..n].iter().filter(|(s, ..)| s == slot).count();
            if many {
                format!("{slot}[{position}]")
            } else {
                slot.clone()
            }
        })
        .collect()
}

/// The manifests of the stages a stage reads, by stage index: only those, so that handing
/// them to a running stage costs its inputs, not the whole plan.
type Upstream = BTreeMap<usize, Manifest>;

fn upstream_of(stage: &PlannedStage, manifests: &[Option<Manifest>]) -> Upstream {
    stage
        .inputs
        .iter()
        .filter_map(|(_, from, _)| Some((*from, manifests[*from].clone()?)))
        .collect()
}

fn key_parts(
    plan: &Plan,
    stage: &PlannedStage,
    upstream: &Upstream,
    cache: &Cache,
) -> Result<Option<(KeyParts, BTreeMap<String, InputRef>)>, String> {
    let mut inputs = BTreeMap::new();
    let mut refs = BTreeMap::new();
    for (slot, (_, from, output)) in input_labels(stage).iter().zip(&stage.inputs) {
        let Some(m) = upstream.get(from) else {
            return Ok(None);
        };
        let Some(a) = m.outputs.get(output) else {
            return Err(format!(
                "stage `{}` recorded no output `{output}`",
                plan.stages[*from].name
            ));
        };
        inputs.insert(slot.clone(), a.hash.clone());
        refs.insert(
            slot.clone(),
            InputRef {
                stage: plan.stages[*from].name.clone(),
                output: output.clone(),
                hash: a.hash.clone(),
            },
        );
    }
    let parts = KeyParts {
        kind: stage.kind.clone(),
        version: stage.stage.version(),
        params: stage.params.clone(),
        seed: plan.seed,
        inputs,
        external: external_hash(plan, stage, cache)?,
        backend: stage.stage.backend().map(str::to_string),
    };
    Ok(Some((parts, refs)))
}

/// Why the stage must run, compared with the last recorded run of this variant.
fn reasons(
    cache: &Cache,
    previous: Option<&RunRecord>,
    name: &str,
    parts: &KeyParts,
    key: &str,
) -> Vec<String> {
    let Some(old_key) = previous.and_then(|r| {
        r.stages
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, k)| k.clone())
    }) else {
        return vec!["never run in this pipeline variant".into()];
    };
    if old_key == key {
        return vec!["outputs are missing from the cache or corrupt".into()];
    }
    match cache.manifest(&old_key) {
        Some(old) => {
            let r = parts.changes_since(&old);
            if r.is_empty() {
                vec!["cache key changed".into()]
            } else {
                r
            }
        }
        None => vec!["its last run's record was removed from the cache".into()],
    }
}

#[allow(clippy::too_many_arguments)]
fn execute(
    plan: &Plan,
    index: usize,
    upstream: &Upstream,
    cache: &Cache,
    previous: Option<&RunRecord>,
    reporter: &Reporter,
    cancel: &AtomicBool,
    executor: &dyn Executor,
) -> Outcome {
    let stage = &plan.stages[index];
    let (parts, refs) = match key_parts(plan, stage, upstream, cache) {
        Ok(Some(p)) => p,
        Ok(None) => unreachable!("a stage starts only after its inputs"),
        Err(e) => return Outcome::Failed(e),
    };
    let key = parts.key();
    let cached = |m: Manifest| cached_outcome(stage, &key, m, reporter, State::Cached);
    let forced = plan.force.contains(&stage.name);
    if let Some(m) = (cache.manifest(&key)).filter(|m| !forced && cache.outputs_present(m)) {
        return cached(m);
    }
    let why = if forced {
        vec!["forced (--force)".to_string()]
    } else {
        reasons(cache, previous, &stage.name, &parts, &key)
    };
    let on_wait = || {
        reporter.line(&format!(
            "[{}] waiting for another run on stage {} (it computes the same key {})",
            stage.name,
            stage.name,
            &key[..8]
        ))
    };
    let lock = match cache.lock_stage(&key, on_wait) {
        Ok(lock) => lock,
        Err(e) => return Outcome::Failed(e.to_string()),
    };
    if let Some(m) = (cache.manifest(&key)).filter(|m| !forced && cache.outputs_present(m)) {
        return cached(m);
    }
    if !forced {
        match cache.fetch_remote(&key) {
            Ok(OnRemote::Whole(m)) => {
                reporter.line(&format!(
                    "[{}] fetched ({}) from the remote cache",
                    stage.name,
                    &key[..8]
                ));
                return cached_outcome(stage, &key, *m, reporter, State::Remote);
            }
            Ok(OnRemote::Damaged(why)) => reporter.line(&format!(
                "warning: [{}] {why}: computing it again",
                stage.name
            )),
            Ok(OnRemote::Absent) => {}
            Err(e) => return Outcome::Failed(e.to_string()),
        }
    }

    let mut inputs = Inputs::new();
    for (label, (slot, from, output)) in input_labels(stage).iter().zip(&stage.inputs) {
        let hash = &refs[label].hash;
        match cache.read_artifact(hash) {
            Ok(table) => inputs.insert(slot, table),
            Err(e @ (CacheError::Corrupt { .. } | CacheError::Missing { .. })) => {
                cache.discard(hash);
                if let Some(m) = upstream.get(from) {
                    cache.remove_manifest(&m.key);
                }
                return Outcome::CorruptInput {
                    upstream: *from,
                    message: format!(
                        "{e} (output `{output}` of stage `{}`); recomputing it",
                        plan.stages[*from].name
                    ),
                };
            }
            Err(e) => return Outcome::Failed(e.to_string()),
        }
    }

    let work = Work {
        plan,
        stage,
        key: &key,
        parts: &parts,
        refs,
        inputs,
        lock,
        why: &why,
        cache,
        reporter,
        cancel,
    };
    match executor.compute(work) {
        Computed::Done(m) => {
            let r = StageReport::of(stage, &key, State::Executed, &m, why);
            Outcome::Done(m, r)
        }
        Computed::Stopped(error) => Outcome::Interrupted { key, error },
        Computed::Failed(message) => Outcome::Failed(message),
    }
}

/// What a stage found in the cache reports, saying its stored warnings again, briefly.
fn cached_outcome(
    stage: &PlannedStage,
    key: &str,
    m: Manifest,
    reporter: &Reporter,
    state: State,
) -> Outcome {
    if let Some(line) = cached_warning(&stage.name, &m) {
        reporter.line(&line);
    }
    let report = StageReport::of(stage, key, state, &m, Vec::new());
    Outcome::Done(Box::new(m), report)
}

/// What a cached stage says of the warnings it stored: the first, briefly.
pub fn cached_warning(stage: &str, m: &Manifest) -> Option<String> {
    let first = m.warnings.first()?;
    let short: String = first.chars().take(160).collect();
    let cut = if short.len() < first.len() { "…" } else { "" };
    let more = match m.warnings.len() {
        1 => String::new(),
        n => format!(" (and {} more)", n - 1),
    };
    Some(format!("warning: [{stage}] (cached) {short}{cut}{more}"))
}

/// The stage's outcome if its result is already in the cache (the common case of a
/// rerun), found without a thread of its own; `None` when it must run, or when finding
/// out needs the full path of `execute` (an error to report, a forced stage).
fn already_cached(
    plan: &Plan,
    index: usize,
    upstream: &Upstream,
    cache: &Cache,
    reporter: &Reporter,
) -> Option<Outcome> {
    let stage = &plan.stages[index];
    if plan.force.contains(&stage.name) {
        return None;
    }
    let (parts, _) = key_parts(plan, stage, upstream, cache).ok()??;
    let key = parts.key();
    let m = cache.manifest(&key).filter(|m| cache.outputs_present(m))?;
    Some(cached_outcome(stage, &key, m, reporter, State::Cached))
}

/// The pipeline file as run records name it: its canonical path, so that the same file
/// reached by another relative path finds its records.
pub fn record_file(plan: &Plan) -> String {
    std::fs::canonicalize(&plan.file)
        .unwrap_or_else(|_| plan.file.clone())
        .display()
        .to_string()
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    let text = panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into());
    format!(
        "internal error (the stage panicked: {text}); please report it with the input that caused it"
    )
}

/// How a run is told to stop: `flag` is raised from outside (by Ctrl-C). `arm` is called
/// before the first stage computes, so that a rerun that computes nothing installs no
/// signal handler, whose thread costs a tenth of a no-op rerun's time.
#[derive(Clone, Copy)]
pub struct Cancel<'a> {
    pub flag: &'a AtomicBool,
    pub arm: fn(),
}

impl<'a> Cancel<'a> {
    /// A flag that something else raises; nothing to install.
    pub fn flag(flag: &'a AtomicBool) -> Self {
        Cancel { flag, arm: || {} }
    }
}

/// Runs `plan` on `cache` with up to `jobs` stages at once. Stages whose key is in the
/// cache are not run; a corrupt or missing input is set aside and its producer rerun.
/// The others are computed by `executor` (in this process, or some as Slurm jobs).
pub fn run(
    plan: &Plan,
    cache: &Cache,
    jobs: usize,
    reporter: &Reporter,
    cancel: Cancel,
    executor: &dyn Executor,
) -> Result<Report, RunError> {
    let Cancel { flag: cancel, arm } = cancel;
    let _shared = cache.lock_shared()?;
    match cache.publish_pending() {
        Ok(0) => {}
        Ok(n) => reporter.line(&format!(
            "uploaded {n} result(s) that an earlier run computed but did not upload"
        )),
        // The stages' own lookups on the remote say more, or succeed without it.
        Err(e) => reporter.line(&format!(
            "warning: cannot upload what an earlier run left to upload yet: {e}"
        )),
    }
    let previous = cache.read_run(&plan.pipeline, &record_file(plan), plan.variant_label());
    let n = plan.stages.len();
    #[derive(Clone, PartialEq)]
    enum Status {
        Pending,
        Running,
        Done,
        Failed,
    }
    let mut status = vec![Status::Pending; n];
    let mut manifests: Vec<Option<Manifest>> = vec![None; n];
    let mut reports: Vec<Option<StageReport>> = vec![None; n];
    let mut retries = vec![0; n];
    let mut failure: Option<(String, String)> = None;
    let mut cancelled = false;
    let mut interrupted = Vec::new();
    // Event-driven readiness, linear in the graph: `waiting[d]` counts the inputs of `d`
    // whose producer is not done; a pending stage with none waiting is in `ready`.
    let mut dependents: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, stage) in plan.stages.iter().enumerate() {
        for (_, from, _) in &stage.inputs {
            dependents[*from].push(i);
        }
    }
    let mut waiting: Vec<usize> = plan.stages.iter().map(|s| s.inputs.len()).collect();
    let mut ready: std::collections::BTreeSet<usize> =
        (0..n).filter(|&i| waiting[i] == 0).collect();

    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<(usize, Outcome)>();
        let mut running = 0;
        loop {
            if cancel.load(Ordering::Relaxed) {
                cancelled = true;
            }
            if failure.is_none() && !cancelled {
                while running < jobs.max(1) {
                    // The lowest index first: the pipeline's order where there is a choice.
                    let Some(i) = ready.pop_first() else { break };
                    status[i] = Status::Running;
                    running += 1;
                    let upstream = upstream_of(&plan.stages[i], &manifests);
                    let found = std::panic::catch_unwind(AssertUnwindSafe(|| {
                        already_cached(plan, i, &upstream, cache, reporter)
                    }));
                    if let Ok(Some(outcome)) = found {
                        let _ = tx.send((i, outcome));
                        continue;
                    }
                    arm();
                    let (tx, previous) = (tx.clone(), previous.as_ref());
                    scope.spawn(move || {
                        // A panicking stage fails alone: its lock is released as the
                        // stack unwinds, and the scheduler hears of it like any failure.
                        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
                            execute(
                                plan, i, &upstream, cache, previous, reporter, cancel, executor,
                            )
                        }))
                        .unwrap_or_else(|panic| Outcome::Failed(panic_message(&*panic)));
                        let _ = tx.send((i, outcome));
                    });
                }
            }
            if running == 0 {
                break;
            }
            let (i, outcome) = rx.recv().expect("workers report before exiting");
            running -= 1;
            match outcome {
                Outcome::Done(m, r) => {
                    manifests[i] = Some(*m);
                    reports[i] = Some(r);
                    status[i] = Status::Done;
                    for &d in &dependents[i] {
                        waiting[d] -= 1;
                        if waiting[d] == 0 && status[d] == Status::Pending {
                            ready.insert(d);
                        }
                    }
                }
                Outcome::CorruptInput { upstream, message } => {
                    reporter.line(&format!("warning: [{}] {message}", plan.stages[i].name));
                    retries[i] += 1;
                    if retries[i] > 3 {
                        status[i] = Status::Failed;
                        failure = Some((plan.stages[i].name.clone(), message));
                    } else {
                        status[i] = Status::Pending;
                        if status[upstream] == Status::Done {
                            status[upstream] = Status::Pending;
                            manifests[upstream] = None;
                            for &d in &dependents[upstream] {
                                waiting[d] += 1;
                            }
                            if waiting[upstream] == 0 {
                                ready.insert(upstream);
                            }
                        }
                        if waiting[i] == 0 {
                            ready.insert(i);
                        }
                    }
                }
                Outcome::Failed(message) => {
                    status[i] = Status::Failed;
                    failure.get_or_insert((plan.stages[i].name.clone(), message));
                }
                Outcome::Interrupted { key, error } => {
                    status[i] = Status::Failed;
                    interrupted.push((plan.stages[i].name.clone(), key));
                    match error {
                        StageError::Cancelled => cancelled = true,
                        StageError::Failed(message) => {
                            failure.get_or_insert((plan.stages[i].name.clone(), message));
                        }
                    }
                }
            }
        }
    });

    let report = Report {
        pipeline: plan.pipeline.clone(),
        variant: plan.variant_label().to_string(),
        stages: plan
            .stages
            .iter()
            .zip(reports)
            .zip(&status)
            .map(|((s, r), st)| {
                r.unwrap_or_else(|| StageReport {
                    name: s.name.clone(),
                    kind: s.kind.clone(),
                    key: None,
                    state: if *st == Status::Failed {
                        State::Failed
                    } else {
                        State::Skipped
                    },
                    reasons: Vec::new(),
                    seconds: 0.0,
                    summary: Vec::new(),
                })
            })
            .collect(),
    };
    cache.save_file_index();
    // Even a failed or cancelled run records what it finished (and keeps what the
    // previous run recorded for the rest), so `gc` keeps the results it says are cached.
    let recorded = |name: &str| {
        previous
            .as_ref()
            .and_then(|r| r.stages.iter().find(|(n, _)| n == name))
            .map(|(_, k)| k.clone())
    };
    let mut stages: Vec<(String, String)> = report
        .stages
        .iter()
        .filter_map(|s| {
            let key = s.key.clone().or_else(|| recorded(&s.name))?;
            Some((s.name.clone(), key))
        })
        .collect();
    // A run of some stages (`run P STAGE…`) keeps what the last run recorded of the others.
    if let Some(previous) = previous.as_ref().filter(|_| plan.partial) {
        for (name, key) in &previous.stages {
            if plan.index_of(name).is_none() {
                stages.push((name.clone(), key.clone()));
            }
        }
    }
    let record = RunRecord {
        pipeline: plan.pipeline.clone(),
        variant: plan.variant_label().to_string(),
        file: record_file(plan),
        stages,
        settings: plan.settings.clone(),
        interrupted,
    };
    // The remote's copy of the record is what its `gc` keeps results of.
    let recorded = cache.write_run(&record).and_then(|changed| match changed {
        true => cache.publish_run(&record),
        false => Ok(()),
    });
    if let Some((stage, message)) = failure {
        return Err(RunError::Stage {
            stage,
            message,
            report,
        });
    }
    if cancelled {
        let finished = status.iter().filter(|s| **s == Status::Done).count();
        return Err(RunError::Cancelled { finished, report });
    }
    recorded?;
    Ok(report)
}

/// Fresh or stale, per stage, and why; computes nothing.
pub fn status(plan: &Plan, cache: &Cache) -> Report {
    inspect(plan, cache).0
}

/// The status report, and the manifest of every fresh stage.
pub fn inspect(plan: &Plan, cache: &Cache) -> (Report, Vec<Option<Manifest>>) {
    let previous = cache.read_run(&plan.pipeline, &record_file(plan), plan.variant_label());
    let mut manifests: Vec<Option<Manifest>> = vec![None; plan.stages.len()];
    let mut stages = Vec::new();
    for (i, stage) in plan.stages.iter().enumerate() {
        let mut line = StageReport {
            name: stage.name.clone(),
            kind: stage.kind.clone(),
            key: None,
            state: State::Stale,
            reasons: Vec::new(),
            seconds: 0.0,
            summary: Vec::new(),
        };
        // A stale stage's seconds are those of its last recorded run: what a rerun costs.
        let last = previous
            .as_ref()
            .and_then(|r| r.stages.iter().find(|(n, _)| n == &stage.name))
            .and_then(|(_, k)| cache.manifest(k));
        line.seconds = last.as_ref().map_or(0.0, |m| m.seconds);
        match key_parts(plan, stage, &upstream_of(stage, &manifests), cache) {
            Ok(Some((parts, _))) => {
                let key = parts.key();
                let forced = plan.force.contains(&stage.name);
                match (cache.manifest(&key)).filter(|m| !forced && cache.outputs_present(m)) {
                    Some(m) => {
                        line.state = State::Fresh;
                        line.seconds = m.seconds;
                        line.summary = m.summary.clone();
                        if cache.upload_pending(&key) {
                            line.reasons.push(
                                "computed here, not uploaded yet: the next run with the remote uploads it"
                                    .into(),
                            );
                        }
                        manifests[i] = Some(m);
                    }
                    None if forced => line.reasons = vec!["forced (--force)".into()],
                    None => match cache.remote_manifest(&key) {
                        Some(m) => {
                            line.state = State::Remote;
                            line.seconds = m.seconds;
                            line.summary = m.summary.clone();
                            line.reasons =
                                vec!["on the remote cache: a run takes it from there".into()];
                            manifests[i] = Some(m);
                        }
                        None => {
                            line.reasons =
                                reasons(cache, previous.as_ref(), &stage.name, &parts, &key)
                        }
                    },
                }
                line.key = Some(key);
            }
            Ok(None) => {
                for (slot, from, _) in &stage.inputs {
                    if manifests[*from].is_none() {
                        line.reasons.push(format!(
                            "input `{slot}` (stage `{}`) is stale",
                            plan.stages[*from].name
                        ));
                    }
                }
                // Param changes can be told even before the inputs exist.
                let changes = last
                    .as_ref()
                    .map(|old| param_changes(&old.params, &stage.params))
                    .unwrap_or_default();
                if changes.is_empty() && last.is_some() {
                    line.reasons.push(
                        "may stay cached: it reruns only if those inputs come out different".into(),
                    );
                }
                line.reasons.extend(changes);
            }
            Err(e) => line.reasons.push(e),
        }
        stages.push(line);
    }
    let report = Report {
        pipeline: plan.pipeline.clone(),
        variant: plan.variant_label().to_string(),
        stages,
    };
    (report, manifests)
}

/// The manifest of a stage whose outputs are in the cache for this plan, if fresh.
pub fn fresh_manifest(plan: &Plan, cache: &Cache, stage: &str) -> Result<Manifest, String> {
    let target = plan
        .index_of(stage)
        .ok_or_else(|| format!("no stage `{stage}` in this pipeline"))?;
    let (_, mut manifests) = inspect(plan, cache);
    manifests[target].take().ok_or_else(|| {
        format!(
            "stage `{stage}` has no fresh outputs: run the pipeline first (`volgrasp run {}`)",
            plan.file.display()
        )
    })
}

/// The result the last recorded run of this variant computed for `stage`, whatever has
/// changed since, if it is still in the cache.
pub fn last_recorded_manifest(plan: &Plan, cache: &Cache, stage: &str) -> Option<Manifest> {
    let record = cache.read_run(&plan.pipeline, &record_file(plan), plan.variant_label())?;
    let (_, key) = record.stages.iter().find(|(name, _)| name == stage)?;
    cache.manifest(key).filter(|m| cache.outputs_present(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parts(backend: Option<&str>) -> KeyParts {
        KeyParts {
            kind: "rgan.train".into(),
            version: 2,
            params: serde_json::json!({ "epochs": 3 }),
            seed: 7,
            inputs: BTreeMap::new(),
            external: None,
            backend: backend.map(str::to_string),
        }
    }

    #[test]
    fn the_compute_backend_is_part_of_the_key_and_absent_where_no_stage_names_one() {
        assert_ne!(parts(Some("flex")).key(), parts(Some("tch")).key());
        assert_ne!(parts(None).key(), parts(Some("flex")).key());
        // Without a backend the key is the one earlier releases computed, field for field.
        let json = serde_json::to_string(&parts(None)).unwrap();
        assert!(!json.contains("backend"), "{json}");
    }
}
