//! Heavy stages as Slurm jobs (`--executor slurm`).
//!
//! A stage whose resources say `job = true` (trainings and long evaluations by default;
//! `resources = { job = … }` per stage in the pipeline) is submitted with `sbatch` as a
//! worker: this same volgrasp, running that one stage of the same pipeline, variant and
//! `-s` settings on the same cache (a folder every node sees) and remote. Its inputs are
//! cached by then, so the worker computes exactly that stage and commits it through the
//! cache as any run does; the driver waits for the job and reads the committed manifest.
//! Light stages run in the driving process, since a job takes seconds to start.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::Instant;

use volgrasp_api::StageError;

use crate::executor::{Computed, Executor, Local, Work};
use crate::pipeline::{Plan, PlannedStage, variant_of_label};

/// How to submit workers.
pub struct Slurm {
    /// The volgrasp program the workers run.
    program: PathBuf,
    /// The cache, as an absolute path the nodes see.
    cache: PathBuf,
    remote: Option<String>,
    /// Computes the light stages, in this process.
    local: Local,
}

/// A submitted job.
pub struct Job {
    pub id: String,
    /// Where Slurm writes the worker's output.
    pub log: PathBuf,
}

impl Slurm {
    pub fn new(cache: &Path, remote: Option<&str>) -> Result<Slurm, String> {
        let program = std::env::current_exe()
            .map_err(|e| format!("cannot find the volgrasp program to submit: {e}"))?;
        let cache = std::path::absolute(cache)
            .map_err(|e| format!("cannot name the cache {}: {e}", cache.display()))?;
        Ok(Slurm {
            program,
            cache,
            remote: remote.map(str::to_string),
            local: Local::default(),
        })
    }

    /// Submits `stage` of `plan` (cache key `key`) as a job of its own, writing its output
    /// to `log`.
    pub fn submit(
        &self,
        plan: &Plan,
        stage: &PlannedStage,
        key: &str,
        log: &Path,
    ) -> Result<Job, String> {
        let file = std::fs::canonicalize(&plan.file)
            .map_err(|e| format!("cannot name the pipeline {}: {e}", plan.file.display()))?;
        let log = std::path::absolute(log)
            .map_err(|e| format!("cannot name the job's log {}: {e}", log.display()))?;
        if let Some(folder) = log.parent() {
            std::fs::create_dir_all(folder)
                .map_err(|e| format!("cannot create {}: {e}", folder.display()))?;
        }
        // `--executor local`: the job inherits this environment, VOLGRASP_EXECUTOR included.
        let mut worker = vec![
            quoted(&self.program.to_string_lossy()),
            "--executor".into(),
            "local".into(),
            "--cache".into(),
            quoted(&self.cache.to_string_lossy()),
        ];
        if let Some(remote) = &self.remote {
            worker.extend(["--remote".into(), quoted(remote)]);
        }
        worker.extend(["run".into(), quoted(&file.to_string_lossy())]);
        worker.push(quoted(&stage.name));
        let variant = variant_of_label(plan.variant_label());
        if variant != "base" {
            worker.extend(["--variant".into(), quoted(variant)]);
        }
        for setting in &plan.settings {
            worker.extend(["-s".into(), quoted(setting)]);
        }
        worker.extend(["--jobs".into(), "1".into()]);
        let r = &stage.resources;
        let mut sbatch = Command::new("sbatch");
        sbatch
            .arg("--parsable")
            .arg(format!("--job-name={}", Slurm::job_name(&stage.name, key)))
            .arg(format!("--cpus-per-task={}", r.cpus))
            .arg(format!("--mem={}M", (r.memory_gb * 1024.0).ceil() as u64))
            .arg(format!("--time={}", r.time_minutes))
            .arg(format!("--output={}", log.display()))
            .arg(format!("--chdir={}", plan.base_dir.display()));
        if r.gpus > 0 {
            sbatch.arg(format!("--gres=gpu:{}", r.gpus));
        }
        let out = sbatch
            .arg(format!("--wrap={}", worker.join(" ")))
            .output()
            .map_err(|e| format!("cannot run sbatch (is Slurm installed here?): {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "sbatch refused the job: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        let id = String::from_utf8_lossy(&out.stdout)
            .trim()
            .split(';')
            .next()
            .unwrap_or_default()
            .to_string();
        if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
            return Err(format!("sbatch answered {id:?}, not a job id"));
        }
        Ok(Job { id, log })
    }

    /// The job's state (PENDING, RUNNING, …) while Slurm lists it; `None` once it is gone.
    pub fn state(&self, job: &Job) -> Result<Option<String>, String> {
        let out = Command::new("squeue")
            .args(["-h", "-j", &job.id, "-o", "%T"])
            .output()
            .map_err(|e| format!("cannot run squeue: {e}"))?;
        let state = String::from_utf8_lossy(&out.stdout).trim().to_string();
        // squeue fails on a job id it has already forgotten: the job is over.
        Ok((out.status.success() && !state.is_empty()).then_some(state))
    }

    /// The name of the job that computes `stage` with key `key`.
    pub fn job_name(stage: &str, key: &str) -> String {
        format!("volgrasp-{stage}-{}", &key[..8.min(key.len())])
    }

    /// Every job Slurm lists: (id, name, state).
    pub fn queued(&self) -> Result<Vec<(String, String, String)>, String> {
        let out = Command::new("squeue")
            .args(["-h", "-o", "%i %j %T"])
            .output()
            .map_err(|e| format!("cannot run squeue (is Slurm installed here?): {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "squeue failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|line| {
                let mut words = line.split_whitespace();
                Some((
                    words.next()?.to_string(),
                    words.next()?.to_string(),
                    words.next()?.to_string(),
                ))
            })
            .collect())
    }

    pub fn cancel(&self, job: &Job) {
        let _ = Command::new("scancel").arg(&job.id).status();
    }

    /// The last lines the worker wrote, to say why a job failed.
    pub fn log_tail(&self, job: &Job, lines: usize) -> String {
        let text = std::fs::read_to_string(&job.log).unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        all[all.len().saturating_sub(lines)..].join("\n")
    }
}

/// Stages whose resources ask for a job run as one, and the driver waits for it (Ctrl-C
/// cancels it); the others compute in this process.
impl Executor for Slurm {
    fn compute(&self, work: Work<'_>) -> Computed {
        if !work.stage.resources.job {
            return self.local.compute(work);
        }
        let Work {
            plan,
            stage,
            key,
            why,
            cache,
            reporter,
            cancel,
            lock,
            inputs,
            ..
        } = work;
        // The worker takes the stage's lock and reads the inputs itself, and commits the
        // result.
        drop((lock, inputs));
        let slurm = self;
        let job = match slurm.submit(plan, stage, key, &cache.job_log_path(key)) {
            Ok(job) => job,
            Err(e) => return Computed::Failed(e),
        };
        let r = &stage.resources;
        reporter.line(&format!(
            "[{}] submitted ({}) as Slurm job {} ({} CPUs, {} GB, {} min{}): {}",
            stage.name,
            &key[..8],
            job.id,
            r.cpus,
            r.memory_gb,
            r.time_minutes,
            if r.gpus > 0 {
                format!(", {} GPUs", r.gpus)
            } else {
                String::new()
            },
            why.join("; ")
        ));
        let started = Instant::now();
        let mut last = String::new();
        loop {
            if cancel.load(Ordering::SeqCst) {
                slurm.cancel(&job);
                reporter.line(&format!("[{}] cancelled Slurm job {}", stage.name, job.id));
                return Computed::Stopped(StageError::Cancelled);
            }
            match slurm.state(&job) {
                Ok(Some(state)) => {
                    if state != last {
                        reporter.line(&format!("[{}] Slurm job {} is {state}", stage.name, job.id));
                        last = state;
                    }
                    std::thread::sleep(std::time::Duration::from_millis(300));
                }
                Ok(None) => break,
                Err(e) => return Computed::Failed(e),
            }
        }
        match cache.manifest(key).filter(|m| cache.outputs_present(m)) {
            Some(m) => {
                reporter.line(&format!(
                    "[{}] done in {:.2} s as Slurm job {} ({:.2} s computing)",
                    stage.name,
                    started.elapsed().as_secs_f64(),
                    job.id,
                    m.seconds
                ));
                Computed::Done(Box::new(m))
            }
            None => Computed::Failed(format!(
                "Slurm job {} ended without a result; the end of its log {}:\n{}",
                job.id,
                job.log.display(),
                slurm.log_tail(&job, 12)
            )),
        }
    }
}

/// `s` as one word for the shell that runs `--wrap`.
fn quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn words_are_quoted_for_the_shell() {
        assert_eq!(super::quoted("a b"), "'a b'");
        assert_eq!(super::quoted("it's"), "'it'\\''s'");
    }
}
