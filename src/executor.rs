//! Where a stage computes once the scheduler (run.rs) has its key, has found it in neither
//! cache, holds its lock and has read its inputs. [`Local`] computes it in this process, on
//! a share of the machine's cores; [`crate::slurm::Slurm`] submits the stages whose
//! resources ask for a job and hands the rest to a `Local`. Either commits the result
//! through the cache: artifacts, the log, the manifest (the commit), then the upload.

use std::collections::BTreeMap;
use std::fs::File;
use std::sync::OnceLock;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use volgrasp_api::{Context, Inputs, StageError};

use crate::cache::{Cache, InputRef, Manifest};
use crate::pipeline::{Plan, PlannedStage};
use crate::progress::Reporter;
use crate::run::KeyParts;

/// Which executor a run uses: `--executor`, `VOLGRASP_EXECUTOR` or the pipeline's
/// `[executor]` table, in that order; local by default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExecutorKind {
    Local,
    Slurm,
}

/// A stage ready to compute.
pub struct Work<'a> {
    pub plan: &'a Plan,
    pub stage: &'a PlannedStage,
    pub key: &'a str,
    pub parts: &'a KeyParts,
    /// Its inputs' hashes, as the manifest records them.
    pub refs: BTreeMap<String, InputRef>,
    /// Its inputs, read and verified against their hashes.
    pub inputs: Inputs,
    /// The stage's lock, held until the result is committed (another run waiting on it
    /// then finds the result).
    pub lock: File,
    /// Why it computes (the reasons `status` gives), for messages.
    pub why: &'a [String],
    pub cache: &'a Cache,
    pub reporter: &'a Reporter,
    pub cancel: &'a AtomicBool,
}

/// How a computation ended.
pub enum Computed {
    /// Committed: the manifest.
    Done(Box<Manifest>),
    /// The stage stopped (cancelled, or failed in its own code) after its key was known:
    /// its checkpoints may let the next run resume it.
    Stopped(StageError),
    /// It could not run, or its result could not be committed.
    Failed(String),
}

/// Computes stages and commits their results. One executor serves a whole run; stages
/// side by side call it from several threads.
pub trait Executor: Sync {
    fn compute(&self, work: Work<'_>) -> Computed;
}

/// Computes in this process, the default. The running stages share the machine's cores.
#[derive(Default)]
pub struct Local {
    /// Made when the first stage computes.
    budget: OnceLock<CpuBudget>,
}

impl Local {
    fn budget(&self) -> &CpuBudget {
        self.budget.get_or_init(|| CpuBudget::new(machine_cores()))
    }
}

impl Executor for Local {
    fn compute(&self, work: Work<'_>) -> Computed {
        let Work {
            plan,
            stage,
            key,
            parts,
            refs,
            inputs,
            lock: _lock,
            why,
            cache,
            reporter,
            cancel,
        } = work;
        reporter.line(&format!(
            "[{}] running ({}): {}",
            stage.name,
            &key[..8],
            why.join("; ")
        ));
        let started = Instant::now();
        let sink = reporter.stage(&stage.name);
        let checkpoints = cache.checkpoint_dir(key);
        let ctx =
            Context::new(plan.seed, &plan.base_dir, &sink, cancel).with_checkpoints(&checkpoints);
        // Each running stage gets a thread pool of its own, so a long parallel stage cannot
        // queue a short one's work behind its own (they share the global pool otherwise), as
        // large as the cores the other running stages leave free.
        let cores = self.budget().take();
        let result = match rayon::ThreadPoolBuilder::new()
            .num_threads(cores.count())
            .build()
        {
            Ok(pool) => pool.install(|| stage.stage.run(&stage.params, &inputs, &ctx)),
            Err(_) => stage.stage.run(&stage.params, &inputs, &ctx),
        };
        drop(cores);
        let outputs = match result {
            Ok(o) => o,
            Err(error) => return Computed::Stopped(error),
        };
        let (warnings, log) = (sink.warnings(), sink.log());
        drop(sink);
        let seconds = started.elapsed().as_secs_f64();
        let declared: Vec<&str> = stage.stage.outputs().iter().map(|s| s.name).collect();
        for name in outputs.tables.keys() {
            if !declared.contains(&name.as_str()) {
                return Computed::Failed(format!(
                    "produced output `{name}`, which kind `{}` does not declare",
                    stage.kind
                ));
            }
        }
        let mut artifacts = BTreeMap::new();
        for name in declared {
            let Some(table) = outputs.tables.get(name) else {
                return Computed::Failed(format!("did not produce its declared output `{name}`"));
            };
            match cache.write_artifact(table) {
                Ok(a) => artifacts.insert(name.to_string(), a),
                Err(e) => return Computed::Failed(e.to_string()),
            };
        }
        let manifest = Manifest {
            key: key.to_string(),
            kind: stage.kind.clone(),
            version: parts.version,
            stage: stage.name.clone(),
            params: parts.params.clone(),
            seed: parts.seed,
            inputs: refs,
            external: parts.external.clone(),
            backend: parts.backend.clone(),
            outputs: artifacts,
            summary: outputs.summary.clone(),
            warnings,
            seconds,
            provenance: crate::cache::Provenance::now(&plan.base_dir),
        };
        // The log first: a manifest never names a result whose log is still to come. It is
        // informational, so failing to write it fails nothing.
        let _ = cache.write_log(key, &stage_log(stage, &manifest, &log));
        if let Err(e) = cache.write_manifest(&manifest) {
            return Computed::Failed(e.to_string());
        }
        if let Err(e) = cache.publish(&manifest) {
            return Computed::Failed(format!("computed, but not uploaded: {e}"));
        }
        // The outputs are stored: the checkpoints that led to them are no longer needed.
        cache.remove_checkpoints(key);
        reporter.line(&format!("[{}] done in {seconds:.2} s", stage.name));
        Computed::Done(Box::new(manifest))
    }
}

/// The cores this process may use (affinity and cgroup quota), read once: reading them
/// takes a dozen system calls, a fair part of a no-op rerun.
pub fn machine_cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The cores the running stages of a run share: a stage takes those free when it starts
/// (at least one) and gives them back when it ends, so that stages side by side do not
/// start a pool of every core each (cores² threads).
struct CpuBudget {
    free: std::sync::Mutex<usize>,
}

/// Cores taken from a [`CpuBudget`], given back on drop.
struct Cores<'b> {
    budget: &'b CpuBudget,
    /// Threads the stage may run.
    threads: usize,
    /// How many of them were free in the budget (the rest is the one every stage gets).
    taken: usize,
}

impl CpuBudget {
    fn new(cores: usize) -> Self {
        CpuBudget {
            free: std::sync::Mutex::new(cores),
        }
    }

    fn take(&self) -> Cores<'_> {
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        let taken = *free;
        *free = 0;
        Cores {
            budget: self,
            threads: taken.max(1),
            taken,
        }
    }
}

impl Cores<'_> {
    fn count(&self) -> usize {
        self.threads
    }
}

impl Drop for Cores<'_> {
    fn drop(&mut self) {
        *self.budget.free.lock().unwrap_or_else(|e| e.into_inner()) += self.taken;
    }
}

/// The log kept beside a result: what ran, what it said, what it made.
fn stage_log(stage: &PlannedStage, manifest: &Manifest, lines: &[String]) -> String {
    let mut out = format!(
        "stage `{}` (kind `{}`, version {}), key {}\nparams {}\n",
        stage.name,
        stage.kind,
        manifest.version,
        manifest.key,
        crate::pipeline::shown(&manifest.params)
    );
    for line in lines {
        out += line;
        out += "\n";
    }
    out += &format!("{:9.2} s  done\n", manifest.seconds);
    for line in &manifest.summary {
        out += &format!("summary: {line}\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_side_by_side_share_the_cores_and_give_them_back() {
        let budget = CpuBudget::new(4);
        let first = budget.take();
        assert_eq!(first.count(), 4);
        // Nothing is free: the next stage still runs, on one thread.
        let second = budget.take();
        assert_eq!(second.count(), 1);
        drop(first);
        let third = budget.take();
        assert_eq!(third.count(), 4);
        drop(second);
        drop(third);
        assert_eq!(
            budget.take().count(),
            4,
            "the one extra thread is not a core"
        );
    }
}
