//! The contract between the volgrasp engine and the stages it runs.
//!
//! A stage kind is a type implementing [`Stage`]: a pure function of its typed
//! [`Stage::Params`], its input tables and the [`Context`] (seed, threads, progress,
//! cancellation). The engine never looks inside params or tables; it only hashes them,
//! caches them and hands them on. Stage crates depend on this crate, never on the engine.

mod context;
pub mod files;
pub mod report;
mod table;

pub use arrow_array;
pub use arrow_schema;
pub use context::{Context, Progress, ProgressSink};
pub use table::{Inputs, Outputs, TableBuilder, aligned, column, list_column, list_values};

use std::path::{Path, PathBuf};

use serde::{Serialize, de::DeserializeOwned};

/// A named input or output of a stage kind, with a line of documentation.
#[derive(Debug, Clone, Copy)]
pub struct Slot {
    pub name: &'static str,
    pub doc: &'static str,
    /// An input that takes a list of tables (`in = { x = ["a", "b"] }`), in order.
    pub many: bool,
    /// Of an input: the columns it reads; of an output: columns it surely has (see
    /// [`columns`]). `check` refuses an input wired to an output without them; empty
    /// says nothing.
    pub columns: &'static [&'static str],
}

impl Slot {
    pub const fn new(name: &'static str, doc: &'static str) -> Self {
        Slot {
            name,
            doc,
            many: false,
            columns: &[],
        }
    }

    /// An input slot fed by any number of tables, read with [`Inputs::get_all`].
    pub const fn many(name: &'static str, doc: &'static str) -> Self {
        Slot {
            name,
            doc,
            many: true,
            columns: &[],
        }
    }

    pub const fn with_columns(mut self, columns: &'static [&'static str]) -> Self {
        self.columns = columns;
        self
    }
}

/// The columns of the tables stages hand each other, which `check` matches between an
/// output and the input wired to it, so that `truth = "scans"` is an error before a run.
pub mod columns {
    /// Objects: a `meshes` table.
    pub const MESHES: &[&str] = &["object_id", "category", "vertices", "triangles"];
    /// Depth views: a `scans` stage's `views`.
    pub const VIEWS: &[&str] = &[
        "object_id",
        "category",
        "view",
        "pose",
        "intrinsics",
        "points",
    ];
    /// One grid per object in its grid box: a `voxels` stage's `grids`.
    pub const GRIDS: &[&str] = &[
        "object_id",
        "category",
        "size",
        "origin_x",
        "origin_y",
        "origin_z",
        "voxel_m",
        "grid",
    ];
    /// One grid per object and view, with the space seen empty: `partials`.
    pub const PARTIALS: &[&str] = &[
        "object_id",
        "category",
        "view",
        "size",
        "origin_x",
        "origin_y",
        "origin_z",
        "voxel_m",
        "grid",
        "free",
    ];
    /// Each object's split.
    pub const SPLIT: &[&str] = &["object_id", "category", "split"];
    /// One grid per object, method and view count.
    pub const RECONSTRUCTIONS: &[&str] = &[
        "object_id",
        "category",
        "split",
        "method",
        "views",
        "size",
        "origin_x",
        "origin_y",
        "origin_z",
        "voxel_m",
        "grid",
    ];
    /// What any per-object table has.
    pub const OBJECTS: &[&str] = &["object_id", "category"];
}

/// Why a stage could not produce its outputs.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// Ctrl-C (or the engine) asked the stage to stop.
    #[error("cancelled")]
    Cancelled,
    /// Something about the inputs, params or files is wrong; the message says what.
    #[error("{0}")]
    Failed(String),
}

impl StageError {
    pub fn msg(message: impl Into<String>) -> Self {
        StageError::Failed(message.into())
    }
}

/// A param that deserialized but does not make sense, or failed to deserialize.
/// `path` is the dotted key inside the stage's table (e.g. `views`, `source.dir`),
/// so the engine can point at the line in the pipeline file.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamError {
    pub path: String,
    pub message: String,
}

impl ParamError {
    pub fn new(path: impl Into<String>, message: impl Into<String>) -> Self {
        ParamError {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// A stage's headline numbers, for `volgrasp compare`: in output `output`, the rows where
/// every `only` column has its value, one number (column `value`) per combination of the
/// `by` columns. `metrics` declares its mean IoU per method, split and view count.
#[derive(Debug, Clone, Copy)]
pub struct Headline {
    pub output: &'static str,
    pub only: &'static [(&'static str, &'static str)],
    pub by: &'static [&'static str],
    pub value: &'static str,
}

/// A stage kind. Implement this, add one line to a registry, and pipelines can use it.
///
/// `Params` must use `#[serde(default, deny_unknown_fields)]` so that unknown keys are
/// errors and omitted keys take documented defaults; the engine hashes the params with
/// defaults filled in, so writing a default explicitly does not change the cache key.
pub trait Stage: Send + Sync + 'static {
    type Params: Serialize + DeserializeOwned + Default + Send + Sync + 'static;

    /// The name used as `kind = "..."` in pipeline files.
    const KIND: &'static str;
    /// Bump whenever a change to the code changes the outputs: it invalidates the cache.
    const VERSION: u32;
    /// One paragraph for `volgrasp kinds`.
    const DOC: &'static str;
    const INPUTS: &'static [Slot];
    /// The first output is the stage's main output: the one `in = { x = "stage" }` names.
    const OUTPUTS: &'static [Slot];
    /// The numbers `volgrasp compare` puts side by side across variants (default: none).
    const HEADLINES: &'static [Headline] = &[];
    /// What it needs from a machine, for executors that run stages elsewhere
    /// (`--executor slurm`); pipelines may override it per stage. Never part of a key.
    const RESOURCES: Resources = Resources::LIGHT;

    /// Checks beyond what the types say (ranges, combinations). Runs before any stage runs.
    fn validate(&self, _params: &Self::Params) -> Result<(), ParamError> {
        Ok(())
    }

    /// Files outside the cache that the stage reads (a folder of meshes, say), resolved
    /// against the pipeline file's folder. Their content is hashed into the cache key.
    fn external_files(
        &self,
        _params: &Self::Params,
        _base: &Path,
    ) -> Result<Vec<PathBuf>, StageError> {
        Ok(Vec::new())
    }

    /// What besides params and inputs decides the bytes this build computes, such as the
    /// compute backend a network runs on (burn's flex, libtorch and wgpu draw different
    /// random numbers). It is part of the cache key, so results of one backend are never
    /// served to another. Default: nothing.
    fn backend(&self) -> Option<&'static str> {
        None
    }

    fn run(
        &self,
        params: &Self::Params,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError>;

    /// What `volgrasp report` shows of this stage's cached results (default: nothing).
    fn report(
        &self,
        _params: &Self::Params,
        _results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        Ok(report::Exhibits::default())
    }
}

/// What a stage needs from a machine (see [`Stage::RESOURCES`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// Worth a job of its own on a cluster, where starting one takes seconds; a light
    /// stage runs in the process that drives the pipeline.
    pub job: bool,
    pub cpus: u32,
    pub memory_gb: f64,
    pub gpus: u32,
    pub time_minutes: u32,
}

impl Resources {
    pub const LIGHT: Resources = Resources {
        job: false,
        cpus: 1,
        memory_gb: 2.0,
        gpus: 0,
        time_minutes: 60,
    };
    /// Trainings and long evaluations.
    pub const HEAVY: Resources = Resources {
        job: true,
        cpus: 2,
        memory_gb: 8.0,
        gpus: 0,
        time_minutes: 24 * 60,
    };
}

/// The object-safe face of a [`Stage`], which the engine's registry holds.
/// Params travel as canonical JSON (sorted keys, defaults filled in).
pub trait DynStage: Send + Sync {
    fn kind(&self) -> &'static str;
    fn version(&self) -> u32;
    fn doc(&self) -> &'static str;
    fn inputs(&self) -> &'static [Slot];
    fn outputs(&self) -> &'static [Slot];
    fn headlines(&self) -> &'static [Headline];
    fn resources(&self) -> Resources;
    /// The params with every default filled in.
    fn default_params(&self) -> serde_json::Value;
    /// Type-checks `raw` (the stage's table less `kind` and `in`) and fills in defaults.
    fn resolve_params(&self, raw: serde_json::Value) -> Result<serde_json::Value, ParamError>;
    fn external_files(
        &self,
        params: &serde_json::Value,
        base: &Path,
    ) -> Result<Vec<PathBuf>, StageError>;
    fn backend(&self) -> Option<&'static str>;
    fn run(
        &self,
        params: &serde_json::Value,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError>;
    fn report(
        &self,
        params: &serde_json::Value,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError>;
}

impl<S: Stage> DynStage for S {
    fn kind(&self) -> &'static str {
        S::KIND
    }
    fn version(&self) -> u32 {
        S::VERSION
    }
    fn doc(&self) -> &'static str {
        S::DOC
    }
    fn inputs(&self) -> &'static [Slot] {
        S::INPUTS
    }
    fn outputs(&self) -> &'static [Slot] {
        S::OUTPUTS
    }
    fn headlines(&self) -> &'static [Headline] {
        S::HEADLINES
    }
    fn resources(&self) -> Resources {
        S::RESOURCES
    }
    fn default_params(&self) -> serde_json::Value {
        serde_json::to_value(S::Params::default()).expect("params serialize to JSON")
    }
    fn resolve_params(&self, raw: serde_json::Value) -> Result<serde_json::Value, ParamError> {
        let params = typed::<S::Params>(raw)?;
        self.validate(&params)?;
        Ok(serde_json::to_value(&params).expect("params serialize to JSON"))
    }
    fn external_files(
        &self,
        params: &serde_json::Value,
        base: &Path,
    ) -> Result<Vec<PathBuf>, StageError> {
        let params = typed::<S::Params>(params.clone()).map_err(|e| StageError::msg(e.message))?;
        Stage::external_files(self, &params, base)
    }
    fn backend(&self) -> Option<&'static str> {
        Stage::backend(self)
    }
    fn run(
        &self,
        params: &serde_json::Value,
        inputs: &Inputs,
        ctx: &Context,
    ) -> Result<Outputs, StageError> {
        let params = typed::<S::Params>(params.clone()).map_err(|e| StageError::msg(e.message))?;
        Stage::run(self, &params, inputs, ctx)
    }
    fn report(
        &self,
        params: &serde_json::Value,
        results: &report::Results,
    ) -> Result<report::Exhibits, StageError> {
        let params = typed::<S::Params>(params.clone()).map_err(|e| StageError::msg(e.message))?;
        Stage::report(self, &params, results)
    }
}

fn typed<P: DeserializeOwned>(raw: serde_json::Value) -> Result<P, ParamError> {
    serde_path_to_error::deserialize(raw).map_err(|err| {
        let path = err.path().to_string();
        let path = if path == "." { String::new() } else { path };
        ParamError::new(path, plain_words(&err.into_inner().to_string()))
    })
}

/// serde's message in a user's words: Rust type names become what they mean, and enum
/// "variants" (a word pipeline files use for something else) become values.
fn plain_words(message: &str) -> String {
    let mut out = message.replace("unknown variant", "unknown value");
    for (rust, plain) in [
        ("expected usize", "expected a non-negative integer"),
        ("expected u64", "expected a non-negative integer"),
        ("expected u32", "expected a non-negative integer"),
        ("expected u8", "expected an integer from 0 to 255"),
        ("expected i64", "expected an integer"),
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected a boolean", "expected true or false"),
        ("expected a sequence", "expected a list"),
        ("expected a map", "expected a table"),
    ] {
        out = out.replace(rust, plain);
    }
    out
}

/// Limits that keep a param from asking for more than the machine has: a stage checks
/// them in [`Stage::validate`], so `check` refuses the pipeline instead of the run
/// aborting on an allocation.
pub mod limits {
    use super::ParamError;

    /// Refuses `value` above `max`, naming the param and the limit.
    pub fn at_most(param: &str, value: usize, max: usize, unit: &str) -> Result<(), ParamError> {
        if value > max {
            return Err(ParamError::new(
                param,
                format!("{value} {unit} is more than the {max} this stage allows"),
            ));
        }
        Ok(())
    }

    /// The memory a stage may plan to use: the machine's physical memory, or 16 GiB where
    /// it cannot be read.
    pub fn memory_bytes() -> u64 {
        std::fs::read_to_string("/proc/meminfo")
            .ok()
            .and_then(|t| {
                let line = t.lines().find(|l| l.starts_with("MemTotal:"))?;
                let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
                Some(kib * 1024)
            })
            .unwrap_or(16 << 30)
    }

    /// Refuses a param whose estimated memory (`bytes`, for `what`) exceeds the machine's.
    pub fn fits_in_memory(param: &str, bytes: f64, what: &str) -> Result<(), ParamError> {
        let limit = memory_bytes();
        if bytes > limit as f64 {
            return Err(ParamError::new(
                param,
                format!(
                    "{what} would need about {:.1} GiB, more than this machine's {:.1} GiB",
                    bytes / (1u64 << 30) as f64,
                    limit as f64 / (1u64 << 30) as f64
                ),
            ));
        }
        Ok(())
    }
}
