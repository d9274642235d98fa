//! The content-addressed cache.
//!
//! ```text
//! cache/
//!   artifacts/ab/<blake3>.arrow   stage outputs, Arrow IPC (LZ4), named by the hash of their bytes
//!   stages/ab/<key>.json          manifest of one stage execution: key, params, input and
//!                                 output hashes, timings; written last, so it is the commit
//!   runs/<pipeline>/<variant>.json  the stage keys of the latest run of each pipeline
//!                                 variant: the roots that `gc` keeps, and what `status` diffs
//!   locks/<key>.lock              held while a stage computes, so two runs compute it once
//!   tmp/                          files being written; renamed into place when complete
//!   lock                          shared by runs, exclusive for `gc`
//! ```
//! Every write goes to `tmp/`, is fsynced, then renamed: a crash leaves either the old
//! state or the new one. Every read of an artifact checks its hash.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use arrow_array::RecordBatch;
use arrow_ipc::CompressionType;
use arrow_ipc::reader::FileReader;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use serde::{Deserialize, Serialize};

const README: &str = "# volgrasp cache\n\nContent-addressed stage outputs (Arrow IPC files under `artifacts/`), one manifest per\nstage execution under `stages/`, the checkpoints of interrupted long stages under `checkpoints/`, and the latest run of each pipeline variant under `runs/`.\nSafe to delete entirely; `volgrasp gc` removes what no recorded run uses and\n`volgrasp verify` checks every file. Read artifacts with pyarrow:\n`pyarrow.ipc.open_file(path).read_all()`.\n";

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{path}: {source}")]
    Io { path: String, source: io::Error },
    #[error("artifact {path} is missing")]
    Missing { path: String },
    #[error("artifact {path} is corrupt: {why}")]
    Corrupt { path: String, why: String },
    #[error("{0}")]
    Busy(String),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// One output of a stage execution, as the manifest records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ArtifactRef {
    pub hash: String,
    pub bytes: u64,
    pub rows: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputRef {
    pub stage: String,
    pub output: String,
    pub hash: String,
}

/// What one stage execution consumed and produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub key: String,
    pub kind: String,
    pub version: u32,
    /// The stage's name in the pipeline that first computed it (informational).
    pub stage: String,
    pub params: serde_json::Value,
    pub seed: u64,
    pub inputs: BTreeMap<String, InputRef>,
    /// blake3 over the external files the stage read (e.g. a mesh folder), if any.
    pub external: Option<String>,
    pub outputs: BTreeMap<String, ArtifactRef>,
    pub summary: Vec<String>,
    pub seconds: f64,
}

/// The stage keys of the latest run of one pipeline variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub pipeline: String,
    pub variant: String,
    pub file: String,
    /// (stage name, key), in dependency order.
    pub stages: Vec<(String, String)>,
}

#[derive(Debug, Default)]
pub struct GcReport {
    pub artifacts: Vec<PathBuf>,
    pub manifests: Vec<PathBuf>,
    pub other: Vec<PathBuf>,
    pub bytes: u64,
}

#[derive(Debug, Default)]
pub struct VerifyReport {
    pub checked: usize,
    pub bad: Vec<String>,
}

#[derive(Clone)]
pub struct Cache {
    root: Arc<PathBuf>,
}

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Cache {
    /// The cache at `root`, created if absent.
    pub fn open(root: &Path) -> Result<Cache, CacheError> {
        for dir in ["artifacts", "stages", "runs", "locks", "tmp"] {
            fs::create_dir_all(root.join(dir)).map_err(io_err(root))?;
        }
        let readme = root.join("README.md");
        if !readme.exists() {
            let _ = fs::write(&readme, README);
        }
        Ok(Cache {
            root: Arc::new(root.to_path_buf()),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn lock_file(&self, path: &Path) -> Result<File, CacheError> {
        OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)
            .map_err(io_err(path))
    }

    /// Held by every run for its duration; `gc` cannot start while one is held.
    pub fn lock_shared(&self) -> Result<File, CacheError> {
        let path = self.root.join("lock");
        let file = self.lock_file(&path)?;
        file.lock_shared().map_err(io_err(&path))?;
        Ok(file)
    }

    /// For `gc`: fails at once if a run is using the cache.
    pub fn lock_exclusive(&self) -> Result<File, CacheError> {
        let path = self.root.join("lock");
        let file = self.lock_file(&path)?;
        file.try_lock().map_err(|_| {
            CacheError::Busy(format!(
                "the cache {} is in use by a running volgrasp; try again when it has finished",
                self.root.display()
            ))
        })?;
        Ok(file)
    }

    /// Blocks while another process computes stage `key`; returns `true` if it had to wait.
    pub fn lock_stage(&self, key: &str) -> Result<(File, bool), CacheError> {
        let path = self.root.join("locks").join(format!("{key}.lock"));
        let file = self.lock_file(&path)?;
        if file.try_lock().is_ok() {
            return Ok((file, false));
        }
        file.lock().map_err(io_err(&path))?;
        Ok((file, true))
    }

    pub fn artifact_path(&self, hash: &str) -> PathBuf {
        self.root
            .join("artifacts")
            .join(&hash[..2])
            .join(format!("{hash}.arrow"))
    }

    /// The folder where the stage computing `key` keeps checkpoints across interrupted runs.
    pub fn checkpoint_dir(&self, key: &str) -> PathBuf {
        self.root.join("checkpoints").join(key)
    }

    fn manifest_path(&self, key: &str) -> PathBuf {
        self.root
            .join("stages")
            .join(&key[..2])
            .join(format!("{key}.json"))
    }

    fn run_path(&self, pipeline: &str, variant: &str) -> PathBuf {
        self.root
            .join("runs")
            .join(pipeline)
            .join(format!("{variant}.json"))
    }

    /// Writes `bytes` to `path` so that `path` is never seen half-written.
    fn write_atomic(&self, path: &Path, bytes: &[u8]) -> Result<(), CacheError> {
        let dir = path.parent().expect("cache paths have a parent");
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let temp = self
            .root
            .join("tmp")
            .join(format!("{}-{n}.tmp", std::process::id()));
        let mut file = File::create(&temp).map_err(io_err(&temp))?;
        file.write_all(bytes)
            .and_then(|_| file.sync_all())
            .map_err(io_err(&temp))?;
        drop(file);
        fs::rename(&temp, path).map_err(io_err(path))?;
        // Make the rename itself durable.
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Stores a table; identical content is stored once.
    pub fn write_artifact(&self, table: &RecordBatch) -> Result<ArtifactRef, CacheError> {
        let bytes = encode(table).map_err(|e| CacheError::Corrupt {
            path: "(new artifact)".into(),
            why: e.to_string(),
        })?;
        let hash = blake3::hash(&bytes).to_hex().to_string();
        let path = self.artifact_path(&hash);
        let present = fs::metadata(&path).is_ok_and(|m| m.len() == bytes.len() as u64);
        if !present {
            self.write_atomic(&path, &bytes)?;
        }
        Ok(ArtifactRef {
            hash,
            bytes: bytes.len() as u64,
            rows: table.num_rows() as u64,
        })
    }

    /// Reads a table, checking that its bytes still hash to its name.
    pub fn read_artifact(&self, hash: &str) -> Result<RecordBatch, CacheError> {
        let path = self.artifact_path(hash);
        let shown = path.display().to_string();
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(CacheError::Missing { path: shown });
            }
            Err(e) => {
                return Err(CacheError::Io {
                    path: shown,
                    source: e,
                });
            }
        };
        let actual = blake3::hash(&bytes).to_hex().to_string();
        if actual != hash {
            return Err(CacheError::Corrupt {
                path: shown,
                why: format!(
                    "its content hashes to {}, not {}",
                    &actual[..12],
                    &hash[..12]
                ),
            });
        }
        decode(&bytes).map_err(|e| CacheError::Corrupt {
            path: shown,
            why: e.to_string(),
        })
    }

    /// Deletes a corrupt artifact (the run has reported it) so that it is rewritten.
    pub fn discard(&self, hash: &str) {
        let _ = fs::remove_file(self.artifact_path(hash));
    }

    /// The manifest of stage `key`, if it exists and parses. A manifest that does not
    /// parse is treated as absent (the stage recomputes and rewrites it).
    pub fn manifest(&self, key: &str) -> Option<Manifest> {
        let bytes = fs::read(self.manifest_path(key)).ok()?;
        serde_json::from_slice::<Manifest>(&bytes)
            .ok()
            .filter(|m| m.key == key)
    }

    /// Whether every output of `manifest` is on disk at its recorded size (cheap: no
    /// hashing, which happens when an artifact is read).
    pub fn outputs_present(&self, manifest: &Manifest) -> bool {
        manifest
            .outputs
            .values()
            .all(|a| fs::metadata(self.artifact_path(&a.hash)).is_ok_and(|m| m.len() == a.bytes))
    }

    pub fn write_manifest(&self, manifest: &Manifest) -> Result<(), CacheError> {
        let bytes = serde_json::to_vec_pretty(manifest).expect("manifests serialize");
        self.write_atomic(&self.manifest_path(&manifest.key), &bytes)
    }

    pub fn remove_manifest(&self, key: &str) {
        let _ = fs::remove_file(self.manifest_path(key));
    }

    pub fn write_run(&self, record: &RunRecord) -> Result<(), CacheError> {
        let bytes = serde_json::to_vec_pretty(record).expect("run records serialize");
        self.write_atomic(&self.run_path(&record.pipeline, &record.variant), &bytes)
    }

    pub fn read_run(&self, pipeline: &str, variant: &str) -> Option<RunRecord> {
        serde_json::from_slice(&fs::read(self.run_path(pipeline, variant)).ok()?).ok()
    }

    fn runs(&self) -> Vec<RunRecord> {
        let mut records = Vec::new();
        for pipeline in fs::read_dir(self.root.join("runs"))
            .into_iter()
            .flatten()
            .flatten()
        {
            for file in fs::read_dir(pipeline.path())
                .into_iter()
                .flatten()
                .flatten()
            {
                if let Ok(bytes) = fs::read(file.path())
                    && let Ok(r) = serde_json::from_slice::<RunRecord>(&bytes)
                {
                    records.push(r);
                }
            }
        }
        records
    }

    fn files_under(&self, dir: &str) -> Vec<PathBuf> {
        let mut out = Vec::new();
        let mut stack = vec![self.root.join(dir)];
        while let Some(d) = stack.pop() {
            for entry in fs::read_dir(&d).into_iter().flatten().flatten() {
                let path = entry.path();
                if path.is_dir() {
                    stack.push(path)
                } else {
                    out.push(path)
                }
            }
        }
        out.sort();
        out
    }

    /// Removes every manifest and artifact that no recorded run references, plus leftover
    /// temporary and lock files. With `dry_run`, only says what it would remove.
    pub fn gc(&self, dry_run: bool) -> Result<GcReport, CacheError> {
        let _lock = self.lock_exclusive()?;
        let keys: BTreeSet<String> = self
            .runs()
            .into_iter()
            .flat_map(|r| r.stages.into_iter().map(|(_, k)| k))
            .collect();
        let mut live_artifacts = BTreeSet::new();
        for key in &keys {
            if let Some(m) = self.manifest(key) {
                live_artifacts.extend(m.outputs.into_values().map(|a| a.hash));
            }
        }
        let mut report = GcReport::default();
        for path in self.files_under("stages") {
            let key = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if !keys.contains(key) {
                report.manifests.push(path);
            }
        }
        for path in self.files_under("artifacts") {
            let hash = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if !live_artifacts.contains(hash) {
                report.bytes += fs::metadata(&path).map_or(0, |m| m.len());
                report.artifacts.push(path);
            }
        }
        report.other.extend(self.files_under("tmp"));
        report.other.extend(self.files_under("locks"));
        if !dry_run {
            for path in report
                .manifests
                .iter()
                .chain(&report.artifacts)
                .chain(&report.other)
            {
                fs::remove_file(path).map_err(io_err(path))?;
            }
        }
        Ok(report)
    }

    /// Hashes every artifact and parses every manifest; names each bad file.
    pub fn verify(&self) -> VerifyReport {
        let mut report = VerifyReport::default();
        for path in self.files_under("artifacts") {
            report.checked += 1;
            let name = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("")
                .to_string();
            if let Err(e) = self.read_artifact(&name) {
                report.bad.push(e.to_string());
            }
        }
        for path in self.files_under("stages") {
            report.checked += 1;
            let key = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            match self.manifest(key) {
                None => report
                    .bad
                    .push(format!("{}: manifest does not parse", path.display())),
                Some(m) => {
                    for (name, a) in &m.outputs {
                        if !self.artifact_path(&a.hash).exists() {
                            report.bad.push(format!(
                                "{}: output `{name}` ({}) is missing",
                                path.display(),
                                &a.hash[..12]
                            ));
                        }
                    }
                }
            }
        }
        report
    }
}

fn encode(table: &RecordBatch) -> Result<Vec<u8>, arrow_schema::ArrowError> {
    let options =
        IpcWriteOptions::default().try_with_compression(Some(CompressionType::LZ4_FRAME))?;
    let mut bytes = Vec::new();
    let mut writer = FileWriter::try_new_with_options(&mut bytes, &table.schema(), options)?;
    writer.write(table)?;
    writer.finish()?;
    drop(writer);
    Ok(bytes)
}

fn decode(bytes: &[u8]) -> Result<RecordBatch, arrow_schema::ArrowError> {
    let reader = FileReader::try_new(io::Cursor::new(bytes), None)?;
    let schema = reader.schema();
    let batches = reader.collect::<Result<Vec<_>, _>>()?;
    arrow_select::concat::concat_batches(&schema, &batches)
}
