//! Helpers for end-to-end tests: a temporary project folder with its own cache, and the
//! `volgrasp` binary run in it.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::AtomicBool;

use volgrasp::cache::Cache;
use volgrasp::pipeline::{PipelineFile, Plan};
use volgrasp::{Registry, run};

pub struct Project {
    pub dir: tempfile::TempDir,
}

pub struct Ran {
    pub code: i32,
    pub stdout: String,
    pub stderr: String,
}

impl Ran {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("not JSON ({e}):\n{}\n{}", self.stdout, self.stderr))
    }

    /// stage name → state, from a `--json` run or status.
    /// Asserts that every stage of a `--json` run or status is in `state`.
    #[allow(dead_code)] // not every test binary uses it
    pub fn assert_all(&self, state: &str) {
        let states = self.states();
        assert!(
            states.iter().all(|(_, s)| s == state),
            "not all {state}: {states:?}"
        );
    }

    pub fn states(&self) -> Vec<(String, String)> {
        self.json()["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s["name"].as_str().unwrap().to_string(),
                    s["state"].as_str().unwrap().to_string(),
                )
            })
            .collect()
    }

    /// The cache key of `stage` in a `--json` run or status.
    pub fn key(&self, stage: &str) -> String {
        self.json()["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == stage)
            .unwrap_or_else(|| panic!("no stage {stage}"))["key"]
            .as_str()
            .unwrap()
            .to_string()
    }

    pub fn state(&self, stage: &str) -> String {
        self.states()
            .into_iter()
            .find(|(n, _)| n == stage)
            .unwrap_or_else(|| panic!("no stage {stage}"))
            .1
    }
}

/// A small, fast pipeline exercising every geometry stage.
pub const SMALL: &str = r#"
[pipeline]
name = "small"
seed = 3

[stage.objects]
kind = "objects"
per_category = 1
segments = 12

[stage.scans]
kind = "scans"
in = { objects = "objects" }
views = 2
resolution = [48, 48]
keep_depth = true

[stage.voxels]
kind = "voxels"
in = { objects = "objects" }
size = 16

[stage.partials]
kind = "partials"
in = { scans = "scans", voxels = "voxels" }

[stage.split]
kind = "split"
in = { objects = "objects" }

[variant.three_views]
"scans.views" = 3

[variant.fine]
"voxels.size" = 24
"#;

/// Runs `plan` on `cache` in this process, as `volgrasp run` does (without Ctrl-C).
pub fn run_here(plan: &Plan, cache: &Cache, jobs: usize) -> Result<run::Report, run::RunError> {
    run::run(
        plan,
        cache,
        jobs,
        &volgrasp::progress::Reporter::new(),
        run::Cancel::flag(&AtomicBool::new(false)),
        &volgrasp::executor::Local::default(),
    )
}

impl Project {
    /// The base plan of the pipeline file `name` in this project.
    pub fn plan(&self, name: &str, registry: &Registry) -> Plan {
        let file = PipelineFile::load(&self.path(name)).unwrap();
        file.plan(registry, None).unwrap()
    }

    pub fn new() -> Self {
        Project {
            dir: tempfile::tempdir().unwrap(),
        }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.path(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, text).unwrap();
        path
    }

    pub fn command(&self, args: &[&str]) -> Command {
        self.command_with(Path::new(env!("CARGO_BIN_EXE_volgrasp")), args)
    }

    pub fn command_with(&self, program: &Path, args: &[&str]) -> Command {
        let mut c = Command::new(program);
        c.args(args)
            .current_dir(self.dir.path())
            .env("VOLGRASP_CACHE", self.path("cache"))
            .env_remove("RUST_BACKTRACE");
        c
    }

    pub fn run(&self, args: &[&str]) -> Ran {
        finish(self.command(args).output().unwrap())
    }
}

pub fn finish(out: Output) -> Ran {
    let ran = Ran {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    };
    assert!(
        !ran.stderr.contains("panicked"),
        "volgrasp panicked:\n{}",
        ran.stderr
    );
    ran
}

/// The reconstruction stages on a few objects: the two baselines, a tiny R-GAN and the
/// metrics (views 1, 2, 4 and 9; a validation split for the training).
pub const RECONSTRUCTION: &str = r#"
[stage.objects]
kind = "objects"
per_category = 3
segments = 12

[stage.scans]
kind = "scans"
in = { objects = "objects" }
views = 4
resolution = [64, 64]
elevation_deg = 25.0

[stage.voxels]
kind = "voxels"
in = { objects = "objects" }

[stage.partials]
kind = "partials"
in = { scans = "scans", voxels = "voxels" }

[stage.split]
kind = "split"
in = { objects = "objects" }
test_fraction = 0.34
validation_fraction = 0.5

[stage.partial_input]
kind = "partial_input"
in = { partials = "partials", split = "split" }
views = [1, 2, 4, 9]

[stage.space_carving]
kind = "space_carving"
in = { scans = "scans", voxels = "voxels", split = "split" }
views = [1, 2, 4, 9]

[stage.train]
kind = "rgan.train"
in = { partials = "partials", targets = "voxels", split = "split" }
width = 2
latent = 16
hidden = 16
epochs = 2
max_views = 3

[stage.rgan]
kind = "reconstruct"
in = { model = "train.model", partials = "partials", targets = "voxels", split = "split" }
views = [1, 2, 4, 9]

[stage.metrics]
kind = "metrics"
in = { reconstructions = ["rgan", "partial_input", "space_carving"], truth = "voxels" }
"#;
