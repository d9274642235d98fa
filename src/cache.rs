//! The content-addressed cache.
//!
//! ```text
//! cache/
//!   artifacts/ab/<blake3>.arrow   stage outputs, Arrow IPC (LZ4), named by the hash of their bytes
//!   stages/ab/<key>.json          manifest of one stage execution: key, params, input and
//!                                 output hashes, timings; written last, so it is the commit
//!   runs/<pipeline>-<file>/<variant>.json  the stage keys of the latest run of each
//!                                 variant of each pipeline file (<file>: a hash of its
//!                                 path): the roots that `gc` keeps, and what `status` diffs
//!   checkpoints/<key>/            what a long stage keeps to resume from; removed when the
//!                                 stage finishes, and by `gc` once no run record names the
//!                                 stage as interrupted
//!   file-index.json               content hashes of input files outside the cache, by
//!                                 their stat (src/file_index.rs)
//!   locks/<key>.lock              held while a stage computes, so two runs compute it once
//!   pending/<key>                 a result computed with a remote and not uploaded yet
//!   noop/<command>.json           what a fully cached rerun of one command rested on
//!                                 (src/noop.rs): shortcuts, which `gc` removes
//!   tmp/                          files being written; renamed into place when complete
//!   lock                          shared by runs, exclusive for `gc`
//!   .volgrasp-cache               the marker: `gc` and `verify` touch no folder without it
//! ```
//! Every write goes to `tmp/`, is fsynced, then renamed: a crash leaves either the old
//! state or the new one. Every read of an artifact checks its hash. The files themselves
//! are kept by a [`Store`] (src/store.rs): the local [`Folder`], and a remote behind it.
//!
//! Names read back from disk (manifest keys, output hashes, run-record keys) are checked to
//! be content hashes before they name a file, and walks over the cache never follow a
//! symbolic link: a crafted cache cannot make volgrasp read, write or delete outside it.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_ipc::CompressionType;
use arrow_ipc::reader::FileReader;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use serde::{Deserialize, Serialize};

use crate::file_index::FileIndex;
use crate::store::{Folder, Store, io_err};

const MARKER: &str = ".volgrasp-cache";
/// The stat-keyed hashes of the files stages read from outside the cache.
const FILE_INDEX: &str = "file-index.json";
/// Shared by runs, exclusive for `gc`.
const RUN_LOCK: &str = "lock";
const CHECKPOINTS: &str = "checkpoints";
/// Marks of results computed with a remote but not uploaded yet.
const PENDING: &str = "pending";
/// The no-op memos of src/noop.rs, one per command.
const NOOP_MEMOS: &str = "noop";
const README_TITLE: &str = "# volgrasp cache";
const README: &str = "# volgrasp cache\n\nContent-addressed stage outputs (Arrow IPC files under `artifacts/`), one manifest per\nstage execution under `stages/`, the checkpoints of interrupted long stages under `checkpoints/`, and the latest run of each pipeline variant under `runs/`; `file-index.json` remembers the hashes of input files by their size and times.\nSafe to delete entirely; `volgrasp gc` removes what no recorded run uses and\n`volgrasp verify` checks every file. Read artifacts with pyarrow:\n`pyarrow.ipc.open_file(path).read_all()`.\n";

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{path}: {source}{}", full_disk_hint(source))]
    Io { path: String, source: io::Error },
    #[error("artifact {path} is missing")]
    Missing { path: String },
    #[error("artifact {path} is corrupt: {why}")]
    Corrupt { path: String, why: String },
    #[error("{0}")]
    Busy(String),
    #[error(
        "{0}; the local cache is intact: run again once the remote answers, or without --remote"
    )]
    Remote(String),
    #[error("{0}")]
    NotACache(String),
}

/// Whether `s` can be a blake3 content hash or cache key as volgrasp writes them: 64
/// lowercase hex digits. Anything else read from disk is refused before it names a file.
pub fn is_hash(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// What to do when the cache's disk is full: the error alone names only a temporary file.
fn full_disk_hint(e: &io::Error) -> &'static str {
    if e.kind() == io::ErrorKind::StorageFull {
        "; the cache's disk is full: free space (`volgrasp gc` removes unused results) or \
         move the cache to a larger disk with --cache, then run again to resume"
    } else {
        ""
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
    /// The compute backend, for stages whose bytes depend on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
    pub outputs: BTreeMap<String, ArtifactRef>,
    pub summary: Vec<String>,
    /// What the stage warned of when it ran, said again (briefly) when it is cached.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    pub seconds: f64,
    /// Where and when the stage ran; not part of the key.
    #[serde(default)]
    pub provenance: Provenance,
}

/// Where a stage's outputs came from: informational, never part of a key.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Seconds since 1970 when the stage finished.
    pub finished_unix: u64,
    pub host: String,
    pub volgrasp_version: String,
    /// `git rev-parse HEAD` in the pipeline's folder, when it is in a repository.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub git_revision: Option<String>,
    /// The remote cache this manifest was taken from, whose outputs may not be here yet.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fetched_from: Option<String>,
}

impl Provenance {
    /// The provenance of a stage finishing now, run from a pipeline in `folder`.
    pub fn now(folder: &Path) -> Provenance {
        let finished_unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let host = fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .or_else(|_| std::env::var("HOSTNAME"))
            .unwrap_or_default();
        let git_revision = std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .current_dir(folder)
            .stderr(std::process::Stdio::null())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
        Provenance {
            finished_unix,
            host,
            volgrasp_version: env!("CARGO_PKG_VERSION").to_string(),
            git_revision,
            fetched_from: None,
        }
    }
}

/// The stage keys of the latest run of one pipeline variant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub pipeline: String,
    pub variant: String,
    pub file: String,
    /// (stage name, key), in dependency order.
    pub stages: Vec<(String, String)>,
    /// The `-s stage.param=value` arguments of the run, if any.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub settings: Vec<String>,
    /// (stage name, key) of the stages a failed or cancelled run stopped in the middle of:
    /// their checkpoints are kept for the run that resumes them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub interrupted: Vec<(String, String)>,
}

/// A stage result `gc` removes: the stage that computed it, its kind, the pipeline and
/// variant that last used it ("?" when no record says), and the bytes of its outputs
/// that go with it.
#[derive(Debug)]
pub struct GcResult {
    pub stage: String,
    pub kind: String,
    pub pipeline: String,
    pub variant: String,
    pub bytes: u64,
}

#[derive(Debug, Default)]
pub struct GcReport {
    pub artifacts: Vec<PathBuf>,
    pub manifests: Vec<PathBuf>,
    /// Each removed manifest that could be read.
    pub results: Vec<GcResult>,
    /// Records of runs older than the last `keep_last` of their variant (among `other`).
    pub forgotten_runs: usize,
    /// Checkpoint folders of stages no recorded run is still computing or may resume.
    pub checkpoints: Vec<PathBuf>,
    pub other: Vec<PathBuf>,
    pub bytes: u64,
}

/// What `gc` swept from the remote.
#[derive(Debug, Default)]
pub struct RemoteGcReport {
    /// Run records read, whose stages were kept.
    pub runs: usize,
    /// Names of the objects removed (or that would be), under the remote's prefix.
    pub removed: Vec<String>,
    pub bytes: u64,
    /// Unreferenced objects younger than the grace period, left for now.
    pub young: usize,
}

#[derive(Debug, Default)]
pub struct VerifyReport {
    pub checked: usize,
    pub bad: Vec<String>,
    /// Files `--repair` removed so that the next run recomputes them.
    pub repaired: Vec<PathBuf>,
}

#[derive(Clone)]
pub struct Cache {
    local: Arc<Folder>,
    files: Arc<FileIndex>,
    /// The shared tier behind this one (`--remote`), if any: see src/remote.rs.
    remote: Option<Arc<dyn Store>>,
}

impl From<crate::remote::RemoteError> for CacheError {
    fn from(e: crate::remote::RemoteError) -> Self {
        CacheError::Remote(e.to_string())
    }
}

/// What the remote has of a stage.
#[derive(Debug)]
pub enum OnRemote {
    /// Its manifest, and every output it names.
    Whole(Box<Manifest>),
    /// A manifest, but not whole: why (the stage is computed, and replaces it).
    Damaged(String),
    Absent,
}

impl Cache {
    /// The cache at `root`, created if absent. A folder that holds other things and is not
    /// a volgrasp cache is refused rather than filled.
    pub fn open(root: &Path) -> Result<Cache, CacheError> {
        let cache = Cache::open_read_only(root)?;
        // The marker first: a run starting beside this one then sees a cache, never a
        // folder that is being filled without one.
        fs::create_dir_all(root).map_err(io_err(root))?;
        let marker = root.join(MARKER);
        if !marker.exists() {
            fs::write(&marker, "1\n").map_err(io_err(&marker))?;
        }
        for dir in ["artifacts", "stages", "runs", "locks", "tmp"] {
            fs::create_dir_all(root.join(dir)).map_err(io_err(root))?;
        }
        let readme = root.join("README.md");
        if !readme.exists() {
            let _ = fs::write(&readme, README);
        }
        Ok(cache)
    }

    /// The cache at `root` for commands that only read it (`status`, `show`, `export`):
    /// creates nothing, so a cache that does not exist yet reads as empty.
    pub fn open_read_only(root: &Path) -> Result<Cache, CacheError> {
        let is_new = fs::read_dir(root).map_or(true, |mut d| d.next().is_none());
        if !is_new && !is_cache(root) {
            return Err(not_a_cache(root));
        }
        Ok(Cache {
            local: Arc::new(Folder::new(root)),
            files: Arc::new(FileIndex::new(root.join(FILE_INDEX))),
            remote: None,
        })
    }

    /// An existing cache, for commands that remove or judge files (`gc`, `verify`): creates
    /// nothing, and refuses a folder without the cache's marker or whose folders are links.
    pub fn open_existing(root: &Path) -> Result<Cache, CacheError> {
        if !is_cache(root) {
            return Err(not_a_cache(root));
        }
        for dir in [
            "artifacts",
            "stages",
            "runs",
            "locks",
            "tmp",
            "checkpoints",
            "logs",
            PENDING,
        ] {
            let path = root.join(dir);
            if fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()) {
                return Err(CacheError::NotACache(format!(
                    "{} is a symbolic link; volgrasp does not follow links out of its cache \
                     (replace it with the folder it points to)",
                    path.display()
                )));
            }
        }
        Cache::open(root)
    }

    pub fn root(&self) -> &Path {
        self.local.root()
    }

    /// This cache with `remote` behind it: what is not here is looked up there (and
    /// verified) before it is computed, and what is computed is uploaded.
    pub fn with_remote(mut self, remote: impl Store + 'static) -> Cache {
        self.remote = Some(Arc::new(remote));
        self
    }

    pub fn remote(&self) -> Option<&dyn Store> {
        self.remote.as_deref()
    }

    /// The blake3 hash of a file outside the cache, memoized by its stat.
    pub fn hash_file(&self, file: &Path) -> std::io::Result<String> {
        self.files.hash(file)
    }

    /// Keeps what [`Cache::hash_file`] learned for the next command.
    pub fn save_file_index(&self) {
        self.files.save(|_, bytes| {
            self.local
                .put(FILE_INDEX, bytes)
                .map_err(|e| std::io::Error::other(e.to_string()))
        });
    }

    /// Held by every run for its duration; `gc` cannot start while one is held.
    pub fn lock_shared(&self) -> Result<File, CacheError> {
        self.local.lock_shared(RUN_LOCK)
    }

    /// For `gc`: fails at once if a run is using the cache.
    pub fn lock_exclusive(&self) -> Result<File, CacheError> {
        self.local.try_lock(RUN_LOCK)?.ok_or_else(|| {
            CacheError::Busy(format!(
                "the cache {} is in use by a running volgrasp; try again when it has finished",
                self.local.location()
            ))
        })
    }

    /// Blocks while another process computes stage `key`, calling `on_wait` first if it
    /// has to wait.
    pub fn lock_stage(&self, key: &str, on_wait: impl FnOnce()) -> Result<File, CacheError> {
        let name = format!("locks/{key}.lock");
        if let Some(file) = self.local.try_lock(&name)? {
            return Ok(file);
        }
        on_wait();
        self.local.lock(&name)
    }

    /// Where the artifact `hash` lives; `hash` must have passed [`is_hash`].
    pub fn artifact_path(&self, hash: &str) -> PathBuf {
        self.local.path(&artifact_name(hash))
    }

    /// Where the manifest of stage `key` lives; `key` must have passed [`is_hash`].
    pub fn manifest_path(&self, key: &str) -> PathBuf {
        self.local.path(&manifest_name(key))
    }

    /// Where the latest run record of `variant` of the pipeline `pipeline` in `file` lives.
    pub fn run_path(&self, pipeline: &str, file: &str, variant: &str) -> PathBuf {
        self.local.path(&run_name(pipeline, file, variant))
    }

    /// Where `volgrasp report` writes the report of a pipeline variant by default. Reports
    /// are derived files: `gc` leaves them alone, and deleting one loses nothing.
    pub fn report_dir(&self, pipeline: &str, variant: &str) -> PathBuf {
        self.local.path(&format!(
            "reports/{}/{}",
            file_safe(pipeline),
            file_safe(variant)
        ))
    }

    /// The file whose content says which stage keys the report of a variant was drawn
    /// from: the same keys, the same report.
    pub fn report_stamp(&self, pipeline: &str, variant: &str) -> PathBuf {
        self.report_dir(pipeline, variant).join(".stage-keys")
    }

    /// The no-op memo of command `id` (src/noop.rs), if there is one.
    pub fn noop_memo(&self, id: &str) -> Option<Vec<u8>> {
        self.local.get(&noop_memo_name(id)).ok()?
    }

    /// Keeps the no-op memo of command `id` (a shortcut: not synced to disk).
    pub fn write_noop_memo(&self, id: &str, bytes: &[u8]) -> Result<(), CacheError> {
        self.local.put_unsynced(&noop_memo_name(id), bytes)
    }

    /// What the stage that computed `key` said while it ran (`show --log`).
    pub fn read_log(&self, key: &str) -> Option<String> {
        if !is_hash(key) {
            return None;
        }
        String::from_utf8(self.local.get(&log_name(key)).ok()??).ok()
    }

    pub fn write_log(&self, key: &str, text: &str) -> Result<(), CacheError> {
        self.local.put(&log_name(key), text.as_bytes())
    }

    /// Where a Slurm job computing `key` writes its output (`--executor slurm`); `gc`
    /// keeps it while it keeps the result, as the stage's log.
    pub fn job_log_path(&self, key: &str) -> PathBuf {
        debug_assert!(is_hash(key), "log name {key:?} is not a hash");
        self.local.path(&format!("logs/slurm/{key}.out"))
    }

    /// The folder where the stage computing `key` keeps checkpoints across interrupted runs.
    pub fn checkpoint_dir(&self, key: &str) -> PathBuf {
        self.local.path(&format!("{CHECKPOINTS}/{key}"))
    }

    /// Once the stage computing `key` is committed, its checkpoints are no longer needed.
    pub fn remove_checkpoints(&self, key: &str) {
        let _ = self.local.remove_tree(&format!("{CHECKPOINTS}/{key}"));
    }

    /// Stores a table; identical content is stored once.
    pub fn write_artifact(&self, table: &RecordBatch) -> Result<ArtifactRef, CacheError> {
        let bytes = encode(table).map_err(|e| CacheError::Corrupt {
            path: "(new artifact)".into(),
            why: e.to_string(),
        })?;
        let hash = blake3::hash(&bytes).to_hex().to_string();
        let name = artifact_name(&hash);
        if !matches!(self.local.size(&name), Ok(Some(n)) if n == bytes.len() as u64) {
            self.local.put(&name, &bytes)?;
        }
        Ok(ArtifactRef {
            hash,
            bytes: bytes.len() as u64,
            rows: table.num_rows() as u64,
        })
    }

    /// Reads a table, checking that its bytes still hash to its name.
    pub fn read_artifact(&self, hash: &str) -> Result<RecordBatch, CacheError> {
        if !is_hash(hash) {
            return Err(CacheError::Corrupt {
                path: format!("artifact {hash:?}"),
                why: "its name is not a content hash".into(),
            });
        }
        let shown = self.artifact_path(hash).display().to_string();
        let bytes = match self.local.get(&artifact_name(hash))? {
            Some(b) => b,
            None if self.remote.is_some() => self.download_artifact(hash)?,
            None => return Err(CacheError::Missing { path: shown }),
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

    /// Fetches artifact `hash` from the remote into this cache, if it is there and hashes
    /// to its name; a corrupt or truncated copy is reported, never stored.
    fn download_artifact(&self, hash: &str) -> Result<Vec<u8>, CacheError> {
        let remote = self.remote.as_ref().expect("called with a remote");
        let name = artifact_name(hash);
        let shown = format!("{}/{name}", remote.location());
        let bytes = remote.get(&name)?.ok_or(CacheError::Missing {
            path: shown.clone(),
        })?;
        let actual = blake3::hash(&bytes).to_hex().to_string();
        if actual != hash {
            // Known bad: removed there, so that the next run computes it again.
            let _ = remote.delete(&name);
            return Err(CacheError::Corrupt {
                path: shown,
                why: format!(
                    "its content hashes to {}, not {} ({} bytes); removed from the remote, so the next run computes it again",
                    &actual[..12],
                    &hash[..12],
                    bytes.len()
                ),
            });
        }
        // A command that only reads may run on a folder that is not a cache yet: it then
        // uses the bytes without keeping them.
        if is_cache(self.local.root()) {
            self.local.put(&name, &bytes)?;
        }
        Ok(bytes)
    }

    /// Deletes a corrupt artifact (the run has reported it) so that it is rewritten, here
    /// and on the remote.
    pub fn discard(&self, hash: &str) {
        if is_hash(hash) {
            let _ = self.local.delete(&artifact_name(hash));
            if let Some(remote) = &self.remote {
                let _ = remote.delete(&artifact_name(hash));
            }
        }
    }

    /// The manifest of stage `key` from the remote, stored here, if the remote has it and
    /// every output it names (the outputs themselves are downloaded when read).
    pub fn fetch_remote(&self, key: &str) -> Result<OnRemote, CacheError> {
        let mut found = self.find_remote(key)?;
        if let (OnRemote::Whole(manifest), Some(remote)) = (&mut found, &self.remote) {
            manifest.provenance.fetched_from = Some(remote.location().to_string());
            self.write_manifest(manifest)?;
        }
        Ok(found)
    }

    /// What [`Cache::fetch_remote`] would fetch, storing nothing (for `status`); `None`
    /// also when the remote does not answer.
    pub fn remote_manifest(&self, key: &str) -> Option<Manifest> {
        match self.find_remote(key) {
            Ok(OnRemote::Whole(m)) => Some(*m),
            _ => None,
        }
    }

    fn find_remote(&self, key: &str) -> Result<OnRemote, CacheError> {
        let Some(remote) = self.remote.as_ref().filter(|_| is_hash(key)) else {
            return Ok(OnRemote::Absent);
        };
        let name = manifest_name(key);
        let Some(bytes) = remote.get(&name)? else {
            return Ok(OnRemote::Absent);
        };
        let Some(manifest) = serde_json::from_slice::<Manifest>(&bytes)
            .ok()
            .filter(|m| m.key == key && m.names_only_hashes())
        else {
            return Ok(OnRemote::Damaged(format!(
                "the remote's {name} is not a manifest volgrasp wrote"
            )));
        };
        if let Some((output, size)) = self.unreadable_output(&manifest, remote.as_ref())? {
            let found = size.map_or("missing".to_string(), |n| format!("{n} bytes"));
            return Ok(OnRemote::Damaged(format!(
                "the remote's copy of output `{output}` is truncated or corrupt ({found}, not {} bytes)",
                manifest.outputs[&output].bytes
            )));
        }
        Ok(OnRemote::Whole(Box::new(manifest)))
    }

    /// The first output of `manifest` that is neither here nor whole on `remote`, with the
    /// size the remote has of it.
    fn unreadable_output(
        &self,
        manifest: &Manifest,
        remote: &dyn Store,
    ) -> Result<Option<(String, Option<u64>)>, CacheError> {
        for (output, a) in &manifest.outputs {
            if self.artifact_here(a) {
                continue;
            }
            let size = remote.size(&artifact_name(&a.hash))?;
            if size != Some(a.bytes) {
                return Ok(Some((output.clone(), size)));
            }
        }
        Ok(None)
    }

    /// Uploads the outputs of `manifest`, then the manifest, each only if absent there.
    /// Returns how many objects were written. Until the manifest is up, a mark under
    /// `pending/` says it must be: a run killed mid-upload, or one whose remote stopped
    /// answering, leaves the mark, and the next run with a remote uploads the result first
    /// ([`Cache::publish_pending`]), although it finds the result here.
    pub fn publish(&self, manifest: &Manifest) -> Result<usize, CacheError> {
        let Some(remote) = &self.remote else {
            return Ok(0);
        };
        let mark = format!("{PENDING}/{}", manifest.key);
        self.local.put(&mark, b"")?;
        let written = self.upload(remote.as_ref(), manifest)?;
        self.local.delete(&mark)?;
        Ok(written)
    }

    /// Uploads what earlier runs computed but could not upload (see [`Cache::publish`]):
    /// how many results.
    pub fn publish_pending(&self) -> Result<usize, CacheError> {
        if self.remote.is_none() {
            return Ok(0);
        }
        let mut published = 0;
        for key in self
            .local
            .entries(PENDING)
            .into_iter()
            .filter(|k| is_hash(k))
        {
            match self.manifest(&key) {
                Some(manifest) => {
                    self.publish(&manifest)?;
                    published += 1;
                }
                // Removed since (gc, or recomputed and replaced): nothing to upload.
                None => self.local.delete(&format!("{PENDING}/{key}"))?,
            }
        }
        Ok(published)
    }

    /// Whether the result of `key` was computed with the remote and is not uploaded yet.
    pub fn upload_pending(&self, key: &str) -> bool {
        self.remote.is_some()
            && is_hash(key)
            && matches!(self.local.size(&format!("{PENDING}/{key}")), Ok(Some(_)))
    }

    fn upload(&self, remote: &dyn Store, manifest: &Manifest) -> Result<usize, CacheError> {
        let mut written = 0;
        for a in manifest.outputs.values() {
            let name = artifact_name(&a.hash);
            if remote.size(&name)? == Some(a.bytes) {
                continue;
            }
            let bytes = self.local.get(&name)?.ok_or_else(|| CacheError::Missing {
                path: self.artifact_path(&a.hash).display().to_string(),
            })?;
            // A copy of another size is corrupt or truncated: replace it.
            remote.delete(&name)?;
            written += usize::from(remote.put_if_absent(&name, &bytes)?);
        }
        // Where this copy came from is said only here.
        let mut shared = manifest.clone();
        shared.provenance.fetched_from = None;
        let bytes = serde_json::to_vec_pretty(&shared).expect("manifests serialize");
        written += usize::from(remote.put_if_absent(&manifest_name(&manifest.key), &bytes)?);
        Ok(written)
    }

    /// Uploads a run record (replacing the remote's), which `gc --remote` keeps results of.
    pub fn publish_run(&self, record: &RunRecord) -> Result<(), CacheError> {
        let Some(remote) = &self.remote else {
            return Ok(());
        };
        let name = run_name(&record.pipeline, &record.file, &record.variant);
        let bytes = serde_json::to_vec_pretty(record).expect("run records serialize");
        remote.put(&name, &bytes)
    }

    /// Mark and sweep on the remote: every manifest a run record there names, and the
    /// artifacts those manifests name, are kept; other manifests and artifacts are removed
    /// once older than `grace`. S3 has no locks, so the grace period is the guarantee: a
    /// run elsewhere uploads each stage's artifacts, then its manifest, and its run record
    /// at the end, and what it uploaded is safe while that run takes less than `grace`.
    pub fn gc_remote(
        &self,
        dry_run: bool,
        grace: std::time::Duration,
    ) -> Result<RemoteGcReport, CacheError> {
        let remote = self
            .remote
            .as_ref()
            .ok_or_else(|| CacheError::Remote("no remote cache to sweep".into()))?;
        let mut report = RemoteGcReport::default();
        let mut keys = BTreeSet::new();
        for listed in remote.list("runs")? {
            let bytes = remote.get(&listed.name)?.unwrap_or_default();
            // A record that cannot be read protects nothing we can name: stop rather than
            // delete what it may protect.
            let record = parse_run(&bytes).map_err(|why| {
                CacheError::Remote(format!(
                    "the remote's run record {} {why}; remove it or fix it before `gc`",
                    listed.name
                ))
            })?;
            report.runs += 1;
            keys.extend(
                record
                    .stages
                    .into_iter()
                    .chain(record.interrupted)
                    .map(|(_, k)| k),
            );
        }
        let mut hashes = BTreeSet::new();
        for key in &keys {
            let Some(bytes) = remote.get(&manifest_name(key))? else {
                continue;
            };
            if let Some(m) = serde_json::from_slice::<Manifest>(&bytes)
                .ok()
                .filter(|m| m.names_only_hashes())
            {
                hashes.extend(m.outputs.into_values().map(|a| a.hash));
            }
        }
        let now = std::time::SystemTime::now();
        for (dir, keep, extension) in [("stages", &keys, ".json"), ("artifacts", &hashes, ".arrow")]
        {
            for listed in remote.list(dir)? {
                let stem = listed
                    .name
                    .rsplit('/')
                    .next()
                    .and_then(|file| file.strip_suffix(extension));
                if stem.is_some_and(|h| keep.contains(h)) {
                    continue;
                }
                if now.duration_since(listed.modified).unwrap_or_default() < grace {
                    report.young += 1;
                    continue;
                }
                if !dry_run {
                    remote.delete(&listed.name)?;
                }
                report.bytes += listed.bytes;
                report.removed.push(listed.name);
            }
        }
        Ok(report)
    }

    /// The manifest of stage `key`, if it exists, parses and names only content hashes. A
    /// manifest that does not is treated as absent (the stage recomputes and rewrites it).
    pub fn manifest(&self, key: &str) -> Option<Manifest> {
        if !is_hash(key) {
            return None;
        }
        let bytes = self.local.get(&manifest_name(key)).ok()??;
        serde_json::from_slice::<Manifest>(&bytes)
            .ok()
            .filter(|m| m.key == key && m.names_only_hashes())
    }

    /// Whether every output of `manifest` can be read: on disk at its recorded size (cheap:
    /// no hashing, which happens when an artifact is read), or on the remote.
    pub fn outputs_present(&self, manifest: &Manifest) -> bool {
        match &self.remote {
            None => manifest.outputs.values().all(|a| self.artifact_here(a)),
            Some(remote) => matches!(self.unreadable_output(manifest, remote.as_ref()), Ok(None)),
        }
    }

    /// Whether artifact `a` is on disk at its recorded size.
    fn artifact_here(&self, a: &ArtifactRef) -> bool {
        matches!(self.local.size(&artifact_name(&a.hash)), Ok(Some(n)) if n == a.bytes)
    }

    pub fn write_manifest(&self, manifest: &Manifest) -> Result<(), CacheError> {
        let bytes = serde_json::to_vec_pretty(manifest).expect("manifests serialize");
        self.local.put(&manifest_name(&manifest.key), &bytes)
    }

    pub fn remove_manifest(&self, key: &str) {
        if is_hash(key) {
            let _ = self.local.delete(&manifest_name(key));
        }
    }

    /// Records a run; an unchanged record is not rewritten, so a fully cached rerun writes
    /// nothing (and works on a full disk). Whether it wrote.
    pub fn write_run(&self, record: &RunRecord) -> Result<bool, CacheError> {
        if self
            .read_run(&record.pipeline, &record.file, &record.variant)
            .as_ref()
            == Some(record)
        {
            return Ok(false);
        }
        let bytes = serde_json::to_vec_pretty(record).expect("run records serialize");
        let (dir, variant) = (
            runs_dir_name(&record.pipeline, &record.file),
            record.variant.as_str(),
        );
        let name = format!("{dir}/{variant}.json");
        // The record it replaces goes to the variant's history, which `gc --keep-last`
        // keeps results of.
        // A damaged record is not worth keeping: it would only fail `verify`.
        if let Some(old) = (self.local.get(&name).ok().flatten()).filter(|b| parse_run(b).is_ok()) {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            let history = format!(
                "{dir}/{HISTORY}/{variant}/{nanos:024}-{}.json",
                std::process::id()
            );
            self.local.put(&history, &old)?;
        }
        self.local.put(&name, &bytes)?;
        Ok(true)
    }

    /// The last run of `variant` of the pipeline `pipeline` in `file` (its canonical path).
    pub fn read_run(&self, pipeline: &str, file: &str, variant: &str) -> Option<RunRecord> {
        parse_run(&self.local.get(&run_name(pipeline, file, variant)).ok()??).ok()
    }

    /// The latest recorded runs of the pipeline `pipeline` in `file`, one per variant.
    pub fn runs_of(&self, pipeline: &str, file: &str) -> Vec<RunRecord> {
        (self.local.list(&runs_dir_name(pipeline, file)))
            .unwrap_or_default()
            .iter()
            .filter(|l| !is_history(Path::new(&l.name)))
            .filter_map(|l| parse_run(&self.local.get(&l.name).ok()??).ok())
            .collect()
    }

    /// Every run record, the earlier runs of each variant (newest first) after the
    /// latest: (record, how many runs of its variant came after it). One that does not
    /// parse is an error, since `gc` would otherwise delete everything it protects.
    fn runs(&self) -> Result<Vec<(RunRecord, usize, PathBuf)>, CacheError> {
        let mut records = Vec::new();
        let mut paths = self.files_under("runs")?;
        // Latest first, then each history newest first: its rank is its age.
        paths.sort_by_key(|p| {
            (
                is_history(p),
                p.parent().map(Path::to_path_buf),
                std::cmp::Reverse(p.clone()),
            )
        });
        let mut age: BTreeMap<PathBuf, usize> = BTreeMap::new();
        for path in paths {
            let rank = if is_history(&path) {
                let folder = path.parent().expect("history records are in a folder");
                let n = age.entry(folder.to_path_buf()).or_insert(0);
                *n += 1;
                *n
            } else {
                0
            };
            let bytes = self.read_file(&path)?;
            let record = parse_run(&bytes).map_err(|why| CacheError::Corrupt {
                path: path.display().to_string(),
                why: format!(
                    "run record {why}; fix or delete it (gc would otherwise remove the results it keeps)"
                ),
            })?;
            records.push((record, rank, path));
        }
        Ok(records)
    }

    /// The files under `dir`, never following a symbolic link (a link is listed as a file:
    /// removing it removes the link, not what it points to).
    fn files_under(&self, dir: &str) -> Result<Vec<PathBuf>, CacheError> {
        Ok(self
            .local
            .list(dir)?
            .into_iter()
            .map(|l| self.local.path(&l.name))
            .collect())
    }

    /// A file that a listing of this cache found.
    fn read_file(&self, path: &Path) -> Result<Vec<u8>, CacheError> {
        (self.local.get(&self.local.name_of(path))?).ok_or_else(|| CacheError::Missing {
            path: path.display().to_string(),
        })
    }

    fn remove_file(&self, path: &Path) -> Result<(), CacheError> {
        self.local.delete(&self.local.name_of(path))
    }

    /// Removes every manifest and artifact that none of the last `keep_last` runs of any
    /// pipeline variant references (at least the latest is kept), the records of older
    /// runs, and leftover temporary and lock files. With `dry_run`, only says what it
    /// would remove.
    pub fn gc(&self, dry_run: bool, keep_last: usize) -> Result<GcReport, CacheError> {
        let _lock = self.lock_exclusive()?;
        let all = self.runs()?;
        // Who last used each key, to name what goes.
        let mut used_by: BTreeMap<&str, (&str, &str)> = BTreeMap::new();
        for (r, _, _) in all.iter().rev() {
            for (_, k) in &r.stages {
                used_by.insert(k.as_str(), (r.pipeline.as_str(), r.variant.as_str()));
            }
        }
        let (runs, forgotten): (Vec<_>, Vec<_>) =
            all.iter().partition(|(_, age, _)| *age < keep_last.max(1));
        let runs: Vec<&RunRecord> = runs.into_iter().map(|(r, _, _)| r).collect();
        let keys: BTreeSet<&str> = runs
            .iter()
            .flat_map(|r| r.stages.iter().map(|(_, k)| k.as_str()))
            .collect();
        let resumable: BTreeSet<&str> = runs
            .iter()
            .flat_map(|r| r.interrupted.iter().map(|(_, k)| k.as_str()))
            .collect();
        let mut live_artifacts = BTreeSet::new();
        for key in &keys {
            if let Some(m) = self.manifest(key) {
                live_artifacts.extend(m.outputs.into_values().map(|a| a.hash));
            }
        }
        let mut report = GcReport::default();
        for path in self.files_under("stages")? {
            let key = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if !keys.contains(key) {
                if let Some(m) = is_hash(key).then(|| self.manifest(key)).flatten() {
                    let bytes = (m.outputs.values())
                        .filter(|a| !live_artifacts.contains(&a.hash))
                        .map(|a| a.bytes)
                        .sum();
                    let (pipeline, variant) = used_by.get(key).copied().unwrap_or(("?", "?"));
                    report.results.push(GcResult {
                        stage: m.stage,
                        kind: m.kind,
                        pipeline: pipeline.to_string(),
                        variant: variant.to_string(),
                        bytes,
                    });
                }
                report.manifests.push(path);
            }
        }
        // A checkpoint folder outlives its stage only when the stage stopped early; once no
        // run record names it as interrupted (the stage finished, or its params moved on),
        // nothing will ever resume from it.
        for entry in self.local.entries(CHECKPOINTS) {
            if !resumable.contains(entry.as_str()) {
                let name = format!("{CHECKPOINTS}/{entry}");
                report.bytes += (self.local.list(&name)?.iter())
                    .map(|l| l.bytes)
                    .sum::<u64>();
                report.checkpoints.push(self.local.path(&name));
            }
        }
        for listed in self.local.list("artifacts")? {
            let path = self.local.path(&listed.name);
            let hash = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if !live_artifacts.contains(hash) {
                report.bytes += listed.bytes;
                report.artifacts.push(path);
            }
        }
        report.other.extend(self.files_under("tmp")?);
        report.other.extend(self.files_under("locks")?);
        // Memos are shortcuts, and what they rest on is going.
        report.other.extend(self.files_under(NOOP_MEMOS)?);
        // A log, or a mark of a result still to upload, goes with its result.
        for dir in ["logs", PENDING] {
            report
                .other
                .extend(self.files_under(dir)?.into_iter().filter(|path| {
                    let key = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
                    !keys.contains(key)
                }));
        }
        report.forgotten_runs = forgotten.len();
        report
            .other
            .extend(forgotten.into_iter().map(|(_, _, path)| path.clone()));
        if !dry_run {
            for path in report
                .manifests
                .iter()
                .chain(&report.artifacts)
                .chain(&report.other)
            {
                self.remove_file(path)?;
            }
            for path in &report.checkpoints {
                self.local.remove_tree(&self.local.name_of(path))?;
            }
        }
        Ok(report)
    }

    /// Hashes every artifact, parses every manifest and run record; names each bad file.
    /// With `repair`, removes bad artifacts and the manifests that need them, so the next
    /// run recomputes those stages instead of trusting a file of the right size.
    pub fn verify(&self, repair: bool) -> Result<VerifyReport, CacheError> {
        let _lock = if repair {
            Some(self.lock_exclusive()?)
        } else {
            None
        };
        let mut report = VerifyReport::default();
        let mut bad_artifacts = BTreeSet::new();
        for path in self.files_under("artifacts")? {
            report.checked += 1;
            let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            let named_right = path.extension().is_some_and(|e| e == "arrow") && is_hash(name);
            let problem = if named_right {
                self.read_artifact(name).err().map(|e| e.to_string())
            } else {
                Some(format!("{}: not a cache file", path.display()))
            };
            if let Some(problem) = problem {
                report.bad.push(problem);
                bad_artifacts.insert(name.to_string());
                report.repaired.push(path);
            }
        }
        for path in self.files_under("stages")? {
            report.checked += 1;
            let key = path.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            let broken = match self.manifest(key) {
                None => {
                    report.bad.push(format!(
                        "{}: not a manifest volgrasp wrote (does not parse, or names files that are not hashes)",
                        path.display()
                    ));
                    true
                }
                Some(m) => {
                    let mut broken = false;
                    for (name, a) in &m.outputs {
                        if bad_artifacts.contains(&a.hash) {
                            broken = true;
                        } else if !self.artifact_path(&a.hash).exists()
                            && m.provenance.fetched_from.is_none()
                        {
                            broken = true;
                            report.bad.push(format!(
                                "{}: output `{name}` ({}) is missing",
                                path.display(),
                                &a.hash[..12]
                            ));
                        }
                    }
                    broken
                }
            };
            if broken {
                report.repaired.push(path);
            }
        }
        let runs = self.files_under("runs")?;
        for path in &runs {
            report.checked += 1;
            match self
                .read_file(path)
                .map_err(|e| e.to_string())
                .and_then(|b| parse_run(&b))
            {
                // An earlier run's record is only history: a damaged one goes with repair.
                Err(_) if repair && is_history(path) => {
                    self.remove_file(path)?;
                    report.repaired.push(path.clone());
                }
                Err(why) => report
                    .bad
                    .push(format!("{}: run record {why}", path.display())),
                Ok(record) => {
                    for (stage, key) in &record.stages {
                        if !self.local.path(&manifest_name(key)).exists() {
                            report.bad.push(format!(
                                "{}: stage `{stage}` ({}) has no manifest: its result was deleted",
                                path.display(),
                                &key[..12]
                            ));
                        }
                    }
                }
            }
        }
        if repair {
            for path in &report.repaired {
                self.remove_file(path)?;
            }
        } else {
            report.repaired.clear();
        }
        Ok(report)
    }
}

impl Manifest {
    /// Whether every file this manifest names is a content hash (so it names a file in
    /// the cache, never `../` or an absolute path).
    fn names_only_hashes(&self) -> bool {
        self.outputs.values().all(|a| is_hash(&a.hash))
            && self.inputs.values().all(|i| is_hash(&i.hash))
    }
}

/// `name` as a file name: letters, digits, `-`, `_` and `.` kept, anything else `_`.
pub fn file_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The folder, beside a pipeline's run records, of the records they replaced.
const HISTORY: &str = "history";

/// Whether `path` is an earlier record: `runs/PIPELINE/history/VARIANT/RECORD.json`.
fn is_history(path: &Path) -> bool {
    let names: Vec<_> = path
        .ancestors()
        .skip(1)
        .take(4)
        .map(Path::file_name)
        .collect();
    matches!(names.as_slice(), [_, Some(h), _, Some(r)] if *h == HISTORY && *r == "runs")
}

/// An artifact's name relative to a cache's root, locally and on a remote; `hash` must
/// have passed [`is_hash`].
fn artifact_name(hash: &str) -> String {
    debug_assert!(is_hash(hash), "artifact name {hash:?} is not a hash");
    format!("artifacts/{}/{hash}.arrow", &hash[..2])
}

/// A manifest's name relative to a cache's root; `key` must have passed [`is_hash`].
fn manifest_name(key: &str) -> String {
    debug_assert!(is_hash(key), "manifest name {key:?} is not a hash");
    format!("stages/{}/{key}.json", &key[..2])
}

/// The log of the stage that computed `key`; `key` must have passed [`is_hash`].
fn log_name(key: &str) -> String {
    debug_assert!(is_hash(key), "log name {key:?} is not a hash");
    format!("logs/{}/{key}.log", &key[..2])
}

/// The folder of the run records of the pipeline `pipeline` in `file` (its canonical
/// path): keyed by both, so that an edited copy of a file that keeps its name has records
/// of its own and cannot orphan the original's results.
fn runs_dir_name(pipeline: &str, file: &str) -> String {
    let file_hash = blake3::hash(file.as_bytes()).to_hex();
    format!("runs/{pipeline}-{}", &file_hash[..12])
}

fn noop_memo_name(id: &str) -> String {
    format!("{NOOP_MEMOS}/{id}.json")
}

fn run_name(pipeline: &str, file: &str, variant: &str) -> String {
    format!("{}/{variant}.json", runs_dir_name(pipeline, file))
}

fn parse_run(bytes: &[u8]) -> Result<RunRecord, String> {
    let record: RunRecord =
        serde_json::from_slice(bytes).map_err(|e| format!("does not parse: {e}"))?;
    match record
        .stages
        .iter()
        .chain(&record.interrupted)
        .find(|(_, key)| !is_hash(key))
    {
        Some((stage, key)) => Err(format!(
            "names stage `{stage}` by {key:?}, which is not a key"
        )),
        None => Ok(record),
    }
}

fn is_cache(root: &Path) -> bool {
    root.join(MARKER).is_file()
        // Caches written before the marker existed start their README with its title.
        || fs::read_to_string(root.join("README.md")).is_ok_and(|t| t.starts_with(README_TITLE))
}

fn not_a_cache(root: &Path) -> CacheError {
    CacheError::NotACache(format!(
        "{} is not a volgrasp cache (it has no {MARKER} file) and is not empty; \
         pass --cache with a new or empty folder, or the folder of an existing cache",
        root.display()
    ))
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
