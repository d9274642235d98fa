use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::StageError;

/// Where a stage reports progress and warnings. The engine draws a bar on a terminal
/// and prints plain lines otherwise; tests use [`Context::quiet`].
pub trait ProgressSink: Send + Sync {
    /// A new phase of `total` items begins (e.g. "views", 1500).
    fn start(&self, unit: &str, total: u64);
    fn advance(&self, items: u64);
    /// A line of news about the work (an epoch's losses).
    fn note(&self, message: &str);
    /// A line worth a person's attention (a repaired mesh, a skipped file).
    fn warn(&self, message: &str);
}

struct Silent;

impl ProgressSink for Silent {
    fn start(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {}
    fn note(&self, _: &str) {}
    fn warn(&self, _: &str) {}
}

/// What a running stage may know about the run: everything else is an input.
pub struct Context<'a> {
    seed: u64,
    base_dir: &'a Path,
    sink: &'a dyn ProgressSink,
    cancel: &'a AtomicBool,
    checkpoints: Option<&'a Path>,
}

static NEVER_CANCELLED: AtomicBool = AtomicBool::new(false);

impl<'a> Context<'a> {
    pub fn new(
        seed: u64,
        base_dir: &'a Path,
        sink: &'a dyn ProgressSink,
        cancel: &'a AtomicBool,
    ) -> Self {
        Context {
            seed,
            base_dir,
            sink,
            cancel,
            checkpoints: None,
        }
    }

    /// Gives the stage a folder that outlives an interrupted run, for checkpoints.
    pub fn with_checkpoints(mut self, dir: &'a Path) -> Self {
        self.checkpoints = Some(dir);
        self
    }

    /// A context that reports nothing and is never cancelled: for tests and examples.
    pub fn quiet(seed: u64) -> Context<'static> {
        static SILENT: Silent = Silent;
        Context {
            seed,
            base_dir: Path::new("."),
            sink: &SILENT,
            cancel: &NEVER_CANCELLED,
            checkpoints: None,
        }
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The folder of the pipeline file; relative paths in params resolve against it.
    pub fn base_dir(&self) -> &Path {
        self.base_dir
    }

    /// A random stream for one item of work, named by `parts` (an object id, a view
    /// index...). Streams depend only on the seed and the name, never on which thread
    /// or in which order items run, so parallel stages stay deterministic.
    pub fn rng(&self, parts: &[&[u8]]) -> ChaCha8Rng {
        let mut hasher = blake3::Hasher::new();
        hasher.update(&self.seed.to_le_bytes());
        for part in parts {
            hasher.update(&(part.len() as u64).to_le_bytes());
            hasher.update(part);
        }
        ChaCha8Rng::from_seed(*hasher.finalize().as_bytes())
    }

    /// Where a long stage keeps checkpoints, if the engine gives it a place: a folder
    /// private to this exact computation (its cache key), kept when the run is interrupted
    /// and removed once the stage's outputs are stored. It may not exist yet.
    pub fn checkpoints(&self) -> Option<&Path> {
        self.checkpoints
    }

    pub fn progress(&self, unit: &str, total: u64) -> Progress<'_> {
        self.sink.start(unit, total);
        Progress { sink: self.sink }
    }

    /// A line of news for a person watching (an epoch's losses); not stored anywhere.
    pub fn note(&self, message: &str) {
        self.sink.note(message);
    }

    pub fn warn(&self, message: &str) {
        self.sink.warn(message);
    }

    /// One warning naming every object of `objects`, "N objects WHAT: a, b, c"; none when
    /// the list is empty.
    pub fn warn_objects<S: AsRef<str>>(&self, objects: &[S], what: &str) {
        if !objects.is_empty() {
            let names: Vec<&str> = objects.iter().map(AsRef::as_ref).collect();
            self.warn(&format!(
                "{} objects {what}: {}",
                names.len(),
                names.join(", ")
            ));
        }
    }

    /// Long loops call this between items so Ctrl-C stops a stage promptly.
    pub fn check_cancelled(&self) -> Result<(), StageError> {
        if self.cancel.load(Ordering::Relaxed) {
            Err(StageError::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// A handle on the current phase's progress; cheap to share across threads.
#[derive(Clone, Copy)]
pub struct Progress<'a> {
    sink: &'a dyn ProgressSink,
}

impl Progress<'_> {
    pub fn advance(&self, items: u64) {
        self.sink.advance(items);
    }
}
