//! The no-op rerun's shortcut, as ninja's log is to a build: a `run` that found every stage
//! of its plan cached leaves a memo of what that answer rested on, and the same command
//! run again, with all of it unchanged, prints the recorded report without parsing the
//! pipeline file, planning, or reading a manifest.
//!
//! The answer rests on the program (its file's stat), the command (pipeline path, stages,
//! variant, `-s` settings), the pipeline file's bytes, and the stat of every cache file the
//! run read to decide: each stage's manifest and outputs, the variant's run record and its
//! report's stamp, kept as one digest of their stats. A memo is written only when all of those had settled (the file index's
//! rule against "racy" timestamps), so that a later change to any of them moves its stat.
//! Stages that read files outside the cache (`source = { dir = … }`) are never memoized:
//! a folder can gain a file in a subfolder without any stat the memo could watch moving.
//!
//! The memo is only ever a shortcut: a missing, unreadable or stale one sends the command
//! down the full path, which writes it anew.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::cache::Cache;
use crate::file_index::Stat;
use crate::pipeline::Plan;
use crate::run::{self, Report, StageReport, State};

/// What makes two `run` commands the same command.
pub struct Command<'a> {
    pub pipeline: &'a Path,
    pub stages: &'a [String],
    pub variant: Option<&'a str>,
    pub settings: &'a [String],
}

impl Command<'_> {
    /// The memo's name: a hash of the program's version and the command's arguments, with
    /// the pipeline file by its canonical path.
    fn id(&self) -> Option<String> {
        let file = std::fs::canonicalize(self.pipeline).ok()?;
        let mut hasher = blake3::Hasher::new();
        let mut part = |bytes: &[u8]| {
            hasher.update(&(bytes.len() as u64).to_le_bytes());
            hasher.update(bytes);
        };
        part(env!("CARGO_PKG_VERSION").as_bytes());
        part(file.as_os_str().as_encoded_bytes());
        part(self.variant.unwrap_or("").as_bytes());
        for list in [self.stages, self.settings] {
            part(&(list.len() as u64).to_le_bytes());
            for item in list {
                part(item.as_bytes());
            }
        }
        Some(hasher.finalize().to_hex().to_string())
    }
}

#[derive(Serialize, Deserialize)]
struct Memo {
    /// blake3 of the pipeline file's bytes.
    pipeline_file: String,
    /// Every cache file the answer rests on.
    files: Vec<PathBuf>,
    /// blake3 over what `stat` said of the program and of each file, in order.
    stats: String,
    pipeline: String,
    variant: String,
    stages: Vec<MemoStage>,
    /// What the cached stages said of their stored warnings.
    warnings: Vec<String>,
}

#[derive(Serialize, Deserialize)]
struct MemoStage {
    name: String,
    kind: String,
    key: String,
    seconds: f64,
    summary: Vec<String>,
}

/// A fully cached rerun, as the full path would have reported it.
pub struct Replayed {
    pub report: Report,
    pub warnings: Vec<String>,
    /// The report page, unchanged since the memo was written.
    pub report_page: PathBuf,
}

/// The report of `command` on the cache at `root` if its memo holds: everything it rests
/// on is as it was. `None` sends the command down the full path.
pub fn replay(root: &Path, command: &Command) -> Option<Replayed> {
    let id = command.id()?;
    let cache = Cache::open_read_only(root).ok()?;
    let memo = cache.noop_memo(&id)?;
    // While `gc` holds the cache, what it is removing must not be reported as cached.
    let _shared = cache.lock_shared().ok()?;
    let memo: Memo = serde_json::from_slice(&memo).ok()?;
    let pipeline_file = std::fs::read(command.pipeline).ok()?;
    let unchanged = blake3::hash(&pipeline_file).to_hex().as_str() == memo.pipeline_file
        && stats_digest(&memo.files, |_| true)?.as_str() == memo.stats;
    if !unchanged {
        return None;
    }
    let stages = (memo.stages.into_iter())
        .map(|s| StageReport {
            name: s.name,
            kind: s.kind,
            key: Some(s.key),
            state: State::Cached,
            reasons: Vec::new(),
            seconds: s.seconds,
            summary: s.summary,
        })
        .collect();
    Some(Replayed {
        report_page: (cache.report_dir(&memo.pipeline, &memo.variant)).join("index.html"),
        report: Report {
            pipeline: memo.pipeline,
            variant: memo.variant,
            stages,
        },
        warnings: memo.warnings,
    })
}

/// After a run of `command` that found every stage of `plan` cached (`report`), keeps a
/// memo for its next rerun where the answer can be watched by stat. Failing to is no
/// error: the next rerun takes the full path.
pub fn remember(cache: &Cache, command: &Command, plan: &Plan, report: &Report) {
    let _ = (|| -> Option<()> {
        if !report.stages.iter().all(|s| s.state == State::Cached) {
            return None;
        }
        let reads_outside = plan.stages.iter().any(|s| {
            (s.stage.external_files(&s.params, &plan.base_dir)).map_or(true, |f| !f.is_empty())
        });
        if reads_outside {
            return None;
        }
        let mut paths = vec![
            cache.run_path(
                &plan.pipeline,
                &run::record_file(plan),
                plan.variant_label(),
            ),
            cache.report_stamp(&plan.pipeline, plan.variant_label()),
        ];
        let (mut stages, mut warnings) = (Vec::new(), Vec::new());
        for s in &report.stages {
            let key = s.key.as_deref()?;
            let manifest = cache.manifest(key)?;
            paths.push(cache.manifest_path(key));
            paths.extend(
                manifest
                    .outputs
                    .values()
                    .map(|a| cache.artifact_path(&a.hash)),
            );
            warnings.extend(run::cached_warning(&s.name, &manifest));
            stages.push(MemoStage {
                name: s.name.clone(),
                kind: s.kind.clone(),
                key: key.to_string(),
                seconds: s.seconds,
                summary: s.summary.clone(),
            });
        }
        let now = SystemTime::now();
        let stats = stats_digest(&paths, |stat| stat.settled_at(now))?;
        let memo = Memo {
            pipeline_file: blake3::hash(&std::fs::read(command.pipeline).ok()?)
                .to_hex()
                .to_string(),
            files: paths,
            stats,
            pipeline: report.pipeline.clone(),
            variant: report.variant.clone(),
            stages,
            warnings,
        };
        let bytes = serde_json::to_vec(&memo).ok()?;
        cache.write_noop_memo(&command.id()?, &bytes).ok()
    })();
}

/// The digest of the stats of the running program (whose file's stat moves when it is
/// rebuilt or reinstalled, and with it possibly any stage's code) and of `files`; `None`
/// if one cannot be read or is not `usable`.
fn stats_digest(files: &[PathBuf], usable: impl Fn(&Stat) -> bool) -> Option<String> {
    let program = std::env::current_exe().ok()?;
    let mut hasher = blake3::Hasher::new();
    for path in std::iter::once(&program).chain(files) {
        let stat = Stat::of_path(path).ok().filter(&usable)?;
        stat.hash_into(&mut hasher);
    }
    Some(hasher.finalize().to_hex().to_string())
}
