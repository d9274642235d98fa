//! The command line's definitions: commands, their arguments and formats (clap).

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use crate::executor::ExecutorKind;

#[derive(Parser)]
#[command(
    name = "volgrasp",
    version,
    about = "Declarative pipelines from partial depth views to solid volumes and task-oriented grasps"
)]
pub(super) struct Cli {
    /// Cache folder (default ./cache).
    #[arg(long, global = true, env = "VOLGRASP_CACHE", default_value = "cache")]
    pub(super) cache: PathBuf,
    /// Set a param for this command only (repeatable), after the variant's: the run is
    /// recorded as a variant of its own, `VARIANT+HASH`, and `compare` shows it.
    #[arg(
        short = 's',
        long = "set",
        global = true,
        value_name = "STAGE.PARAM=VALUE"
    )]
    pub(super) set: Vec<String>,
    /// A shared remote cache behind the local one: `s3://BUCKET/PREFIX` (credentials and
    /// `AWS_ENDPOINT` as for any S3 client) or a folder. Stages are looked up there before
    /// they are computed, and what is computed is uploaded.
    #[arg(long, global = true, env = "VOLGRASP_REMOTE", value_name = "URL")]
    pub(super) remote: Option<String>,
    /// Where stages compute: `local` (default), or `slurm`: stages whose resources ask for
    /// a job (trainings, long evaluations; `resources = { job = … }` per stage) are
    /// submitted with sbatch, on this cache, which every node must see.
    /// The pipeline's `[executor]` table chooses when neither this nor the variable does.
    #[arg(long, global = true, env = "VOLGRASP_EXECUTOR", value_enum)]
    pub(super) executor: Option<ExecutorKind>,
    #[command(subcommand)]
    pub(super) command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
pub(super) enum DagFormat {
    Text,
    Dot,
}

#[derive(Clone, Copy, ValueEnum)]
pub(super) enum RowFormat {
    Table,
    Csv,
    Json,
}

// Deferred: clap builds only the chosen command's arguments, which a no-op rerun,
// answered in a few milliseconds, notices.
#[derive(Subcommand)]
#[command(defer = true)]
pub(super) enum Command {
    /// Run a pipeline (or one variant), skipping stages whose outputs are cached.
    Run {
        pipeline: PathBuf,
        /// Run only these stages and the stages they need (default: all).
        stages: Vec<String>,
        #[arg(long)]
        variant: Option<String>,
        /// Compute this stage again although it is cached (repeat for more); stages below
        /// it rerun only if its outputs come out different.
        #[arg(long)]
        force: Vec<String>,
        /// Say what would run, and how long each took last time, without running.
        #[arg(long)]
        dry_run: bool,
        /// Stages run at once (default: the number of cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Print one JSON document instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Variants side by side: the params that differ and each stage's headline numbers,
    /// from the cache (nothing runs).
    Compare {
        pipeline: PathBuf,
        /// The variants to compare, in this order (`base` is the base pipeline; default:
        /// the base and every variant).
        #[arg(long)]
        variant: Vec<String>,
        #[arg(long, value_enum, default_value = "text")]
        format: crate::compare::Format,
    },
    /// What differs between two variants, or between a variant's last run and the file
    /// now: params and headline numbers.
    Diff {
        pipeline: PathBuf,
        a: String,
        /// Without it: variant A as it last ran against A as the file says now.
        b: Option<String>,
        #[arg(long, value_enum, default_value = "text")]
        format: crate::compare::Format,
    },
    /// Write an HTML report of a variant's results (charts, pictures, tables) from the
    /// cache; nothing runs. `run` writes it too.
    Report {
        pipeline: PathBuf,
        #[arg(long)]
        variant: Option<String>,
        /// Folder to write it in (default: reports/PIPELINE/VARIANT in the cache).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run the base pipeline and every variant, computing shared stages once.
    Sweep {
        pipeline: PathBuf,
        #[arg(long)]
        jobs: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Say per stage whether it is fresh or stale, and why.
    Status {
        pipeline: PathBuf,
        #[arg(long)]
        variant: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Validate a pipeline file (every variant included) without running anything.
    Check { pipeline: PathBuf },
    /// Print the stage graph.
    Dag {
        pipeline: PathBuf,
        #[arg(long)]
        variant: Option<String>,
        #[arg(long, value_enum, default_value = "text")]
        format: DagFormat,
    },
    /// Print a stage output's schema, rows and file.
    Show {
        pipeline: PathBuf,
        stage: String,
        #[arg(long)]
        variant: Option<String>,
        /// Which output (default: the stage's main output).
        #[arg(long)]
        output: Option<String>,
        /// table: a preview; csv and json: every row, for scripts.
        #[arg(long, value_enum, default_value = "table")]
        format: RowFormat,
        /// Rows in the table preview.
        #[arg(long, default_value_t = 5)]
        rows: usize,
        /// Print what the stage said while it computed this result, instead of its rows.
        #[arg(long)]
        log: bool,
    },
    /// Print where a stage's output file is, for scripts (Arrow IPC; fails if stale).
    /// Without a stage: every fresh output as `stage.output<TAB>path`.
    Path {
        pipeline: PathBuf,
        stage: Option<String>,
        #[arg(long)]
        variant: Option<String>,
        /// Which output (default: the stage's main output).
        #[arg(long)]
        output: Option<String>,
    },
    /// Write one object's grid (.ply, .obj, .binvox), one view's depth (.png), or a grasp of
    /// `grasp.eval` for a robot (.json) or to look at with its object (.obj, .ply).
    Export {
        pipeline: PathBuf,
        stage: String,
        #[arg(long)]
        object: String,
        #[arg(long)]
        view: Option<u32>,
        /// A grasp's task (with a `grasp.eval` stage).
        #[arg(long)]
        task: Option<String>,
        /// A grasp's method (with a `grasp.eval` stage).
        #[arg(long)]
        method: Option<String>,
        #[arg(long)]
        variant: Option<String>,
        #[arg(long)]
        output: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Upload a pipeline variant's results (those in the local cache) and its run record to
    /// the remote (`--remote`); what is there already is left alone.
    Push {
        pipeline: PathBuf,
        #[arg(long)]
        variant: Option<String>,
    },
    /// Download a pipeline variant's results from the remote (`--remote`), checking each
    /// against its content hash.
    Pull {
        pipeline: PathBuf,
        #[arg(long)]
        variant: Option<String>,
    },
    /// Remove cached files that no recorded run references.
    Gc {
        #[arg(long)]
        dry_run: bool,
        /// Keep the results of the last N runs of each pipeline variant (default: the
        /// latest only).
        #[arg(long, default_value_t = 1, value_name = "N")]
        keep_last: usize,
        /// With `--remote`: sweep the remote too, removing what no run record there names
        /// once it is older than this many hours (it has no locks; see the README).
        #[arg(long, value_name = "HOURS")]
        remote_grace_hours: Option<f64>,
    },
    /// Check every cached file; exit non-zero naming the bad ones.
    Verify {
        /// Remove the bad files (and the manifests that need them) so the next run
        /// recomputes those stages.
        #[arg(long)]
        repair: bool,
    },
    /// List stage kinds with their inputs, outputs and default params.
    Kinds { kind: Option<String> },
}
