//! Hostile input: crafted caches, variant names that are paths, panicking stages, folders
//! with links, FIFOs and devices, params that ask for more memory than exists, a closed
//! pipe. Each gets an error or a result, never a panic, a hang or a file touched outside
//! the cache.

mod common;

use std::path::Path;

use common::{Project, SMALL};
use volgrasp::Registry;
use volgrasp::api::{Context, Inputs, Outputs, ParamError, Slot, Stage, StageError};
use volgrasp::cache::Cache;

fn check_fails_with(pipeline: &str, needle: &str) {
    let p = Project::new();
    p.write("p.toml", pipeline);
    let r = p.run(&["check", "p.toml"]);
    assert_ne!(r.code, 0, "expected an error for:\n{pipeline}");
    assert!(
        r.stderr.contains(needle),
        "{needle:?} not in:\n{}",
        r.stderr
    );
}

#[test]
fn variant_names_that_are_paths_are_refused() {
    for name in ["/tmp/owned", "../../x", "a.b", "base"] {
        check_fails_with(
            &format!("{SMALL}\n[variant.\"{name}\"]\n\"scans.views\" = 4\n"),
            "variant",
        );
    }
    let p = Project::new();
    p.write("p.toml", SMALL);
    let r = p.run(&["run", "p.toml", "--variant", "../../x"]);
    assert_ne!(r.code, 0);
    assert!(!p.path("x.json").exists() && !p.dir.path().join("../x.json").exists());
}

#[test]
fn sections_of_the_wrong_type_and_odd_values_get_clear_messages() {
    let without_variants = SMALL.split("[variant.").next().unwrap();
    check_fails_with(
        &format!("variant = 3\n{without_variants}"),
        "`variant` must be a table, not an integer",
    );
    check_fails_with(
        "pipeline = \"x\"\n",
        "`pipeline` must be a table, not a string",
    );
    check_fails_with(
        &SMALL.replace("seed = 3", "seed = -1"),
        "seed must be a non-negative integer, not -1",
    );
    check_fails_with(
        &SMALL.replace("views = 2", "views = 2\nfov_deg = nan"),
        "is NaN; params must be finite numbers",
    );
}

#[test]
fn params_that_would_exhaust_memory_are_refused_by_check() {
    for (from, to, needle) in [
        ("views = 2", "views = 1000000000000", "views"),
        ("segments = 12", "segments = 1000000000", "segments"),
        (
            "per_category = 1",
            "per_category = 1000000000",
            "per_category",
        ),
        (
            "resolution = [48, 48]",
            "resolution = [8192, 8192]\nviews = 64",
            "GiB",
        ),
    ] {
        let text = SMALL.replace(from, to);
        let text = if to.contains("views = 64") {
            text.replace("views = 2\n", "")
        } else {
            text
        };
        check_fails_with(&text, needle);
    }
}

/// The artifact and manifest files under `cache`.
fn files_in(dir: &Path) -> Vec<std::path::PathBuf> {
    walkdir::WalkDir::new(dir)
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file())
        .map(|e| e.into_path())
        .collect()
}

#[test]
fn a_manifest_naming_a_file_outside_the_cache_never_deletes_it() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let victim = p.write("victim.arrow", "precious");
    let victim_hash = victim.with_extension("");
    // Point the `objects` manifest's output at the victim, at the victim's size.
    let manifests: Vec<_> = files_in(&p.path("cache/stages"));
    let mut crafted = 0;
    for path in manifests {
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        if m["kind"] == "objects" {
            m["outputs"]["meshes"]["hash"] = victim_hash.display().to_string().into();
            m["outputs"]["meshes"]["bytes"] = 8.into();
            std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
            crafted += 1;
        }
    }
    assert_eq!(crafted, 1);
    let r = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    let relative = p.run(&["verify"]);
    assert_eq!(relative.code, 0, "{}", relative.stdout);
}

#[test]
fn gc_never_follows_links_nor_cleans_a_folder_that_is_not_a_cache() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let outside = p.write("outside/keep.arrow", "keep");
    std::os::unix::fs::symlink(p.path("outside"), p.path("cache/artifacts/zz")).unwrap();
    std::os::unix::fs::symlink(p.path("outside"), p.path("cache/stages/zz")).unwrap();
    let gc = p.run(&["gc"]);
    assert_eq!(gc.code, 0, "{}", gc.stderr);
    assert!(outside.exists(), "gc deleted a file outside the cache");

    // A folder that is not a cache: refused, nothing removed.
    let tmp = p.write("notacache/tmp/work.txt", "work");
    let stages = p.write("notacache/stages/notes.json", "{}");
    for command in [&["gc"][..], &["verify"], &["verify", "--repair"]] {
        let mut args = vec!["--cache", "notacache"];
        args.extend(command);
        let r = p.run(&args);
        assert_ne!(r.code, 0);
        assert!(r.stderr.contains("not a volgrasp cache"), "{}", r.stderr);
    }
    let run = p.run(&["--cache", "notacache", "run", "p.toml"]);
    assert_ne!(run.code, 0);
    assert!(tmp.exists() && stages.exists());
}

#[test]
fn stray_and_crafted_cache_files_are_reported_not_panicked_on() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    p.write("cache/artifacts/x.arrow", "x");
    p.write("cache/stages/x.json", "{}");
    let mut m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&files_in(&p.path("cache/stages"))[0]).unwrap(),
    )
    .unwrap();
    m["key"] = "ab".repeat(32).into();
    m["outputs"] = serde_json::json!({ "meshes": { "hash": "abc", "bytes": 1, "rows": 1 } });
    p.write(
        &format!("cache/stages/ab/{}.json", "ab".repeat(32)),
        &m.to_string(),
    );
    let verify = p.run(&["verify"]);
    assert_ne!(verify.code, 0);
    assert!(
        verify.stdout.contains("x.arrow: not a cache file"),
        "{}",
        verify.stdout
    );
    let gc = p.run(&["gc"]);
    assert_eq!(gc.code, 0, "{}", gc.stderr);
    assert_eq!(p.run(&["verify"]).code, 0);

    // A run record whose key is not a hash: gc refuses rather than guess.
    p.write(
        "cache/runs/small/base.json",
        r#"{"pipeline":"small","variant":"base","file":"p.toml","stages":[["objects","../../x"]]}"#,
    );
    let gc = p.run(&["gc"]);
    assert_ne!(gc.code, 0);
    assert!(gc.stderr.contains("which is not a key"), "{}", gc.stderr);
}

#[test]
fn a_same_size_bit_flip_is_healed_by_verify_repair() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let artifact = files_in(&p.path("cache/artifacts"))
        .into_iter()
        .max_by_key(|f| std::fs::metadata(f).unwrap().len())
        .unwrap();
    let mut bytes = std::fs::read(&artifact).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x40;
    std::fs::write(&artifact, bytes).unwrap();
    assert_ne!(p.run(&["verify"]).code, 0);
    let repair = p.run(&["verify", "--repair"]);
    assert_eq!(repair.code, 0, "{}", repair.stdout);
    assert!(repair.stdout.contains("removed"), "{}", repair.stdout);
    let rerun = p.run(&["run", "p.toml", "--json"]);
    assert!(rerun.states().iter().any(|(_, s)| s == "executed"));
    assert_eq!(p.run(&["verify"]).code, 0);
}

#[test]
fn a_failed_run_records_what_it_finished_so_gc_keeps_it() {
    let p = Project::new();
    p.write(
        "p.toml",
        &(SMALL.to_string()
            + "\n[stage.boom]\nkind = \"objects\"\nsource = { dir = \"missing\" }\n"),
    );
    let r = p.run(&["run", "p.toml", "--jobs", "1"]);
    assert_ne!(r.code, 0);
    let before = files_in(&p.path("cache/artifacts")).len();
    assert!(before > 0);
    assert_eq!(p.run(&["gc"]).code, 0);
    assert_eq!(files_in(&p.path("cache/artifacts")).len(), before);
}

#[test]
fn an_edited_copy_with_the_same_name_does_not_orphan_the_originals_results() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    p.write("copy/p.toml", &SMALL.replace("views = 2", "views = 3"));
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    assert_eq!(p.run(&["run", "copy/p.toml"]).code, 0);
    assert_eq!(p.run(&["gc"]).code, 0);
    let again = p.run(&["run", "p.toml", "--json"]);
    again.assert_all("cached");
}

#[test]
fn a_closed_pipe_ends_the_output_quietly() {
    let p = Project::new();
    let mut child = p
        .command(&["kinds"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}

#[test]
fn mesh_folders_with_link_loops_fifos_devices_and_twins_import_once() {
    let p = Project::new();
    p.write(
        "p.toml",
        "[stage.objects]\nkind = \"objects\"\nsource = { dir = \"meshes\" }\n",
    );
    let tetrahedron = |s: &str| {
        format!("v 0 0 0\nv {s} 0 0\nv 0 {s} 0\nv 0 0 {s}\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    };
    let cube = tetrahedron("0.05");
    p.write("meshes/boxes/cube.obj", &cube);
    p.write(
        "meshes/boxes/cube.off",
        "OFF\n3 1 0\n0 0 0\n0.05 0 0\n0 0.05 0\n3 0 1 2\n",
    );
    std::os::unix::fs::symlink(".", p.path("meshes/a")).unwrap();
    std::os::unix::fs::symlink(".", p.path("meshes/b")).unwrap();
    std::os::unix::fs::symlink("..", p.path("meshes/boxes/self")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", p.path("meshes/boxes/zero.obj")).unwrap();
    let fifo = p.path("meshes/boxes/x.obj");
    let _ = std::process::Command::new("mkfifo").arg(&fifo).status();
    p.write("meshes/huge/big.ply", "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\nproperty float x\nend_header\n");
    p.write("meshes/huge/far.obj", &tetrahedron("1e200"));
    let status = p.run(&["status", "p.toml"]);
    assert_eq!(status.code, 0, "{}", status.stderr);
    let r = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    for needle in [
        "zero.obj",
        "already taken by",
        "big.ply",
        "far.obj",
        "a link back",
    ] {
        assert!(r.stderr.contains(needle), "{needle} not in:\n{}", r.stderr);
    }
    let show = p.run(&["show", "p.toml", "objects", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&show.stdout).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 1, "{rows}");
}

/// A stage kind that panics, for the scheduler's sake.
struct Panics;

impl Stage for Panics {
    type Params = serde_json::Map<String, serde_json::Value>;
    const KIND: &'static str = "test.panics";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Panics.";
    const INPUTS: &'static [Slot] = &[];
    const OUTPUTS: &'static [Slot] = &[Slot::new("out", "nothing")];

    fn validate(&self, _: &Self::Params) -> Result<(), ParamError> {
        Ok(())
    }

    fn run(&self, _: &Self::Params, _: &Inputs, _: &Context) -> Result<Outputs, StageError> {
        let empty: Vec<f64> = Vec::new();
        panic!("index out of bounds: {}", empty.len());
    }
}

#[test]
fn a_panicking_stage_fails_alone_and_releases_its_lock() {
    let p = Project::new();
    p.write(
        "p.toml",
        "[stage.boom]\nkind = \"test.panics\"\n[stage.objects]\nkind = \"objects\"\nper_category = 1\nsegments = 8\n",
    );
    let plan = p.plan("p.toml", &Registry::builtin().with(Panics));
    let cache = Cache::open(&p.path("cache")).unwrap();
    for _ in 0..2 {
        // Twice: a lock left held would make the second run wait forever.
        let err = common::run_here(&plan, &cache, 2).unwrap_err();
        let message = err.to_string();
        assert!(
            message.contains("stage `boom` failed") && message.contains("panicked"),
            "{message}"
        );
    }
}

/// A stage kind that leaves a checkpoint behind and fails when its params say so.
struct Checkpointing;

#[derive(serde::Deserialize, serde::Serialize, Clone, Default, Debug)]
#[serde(default, deny_unknown_fields)]
struct CheckpointingParams {
    fail: bool,
    epochs: u32,
}

impl Stage for Checkpointing {
    type Params = CheckpointingParams;
    const KIND: &'static str = "test.checkpointing";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Writes a checkpoint, then fails or finishes.";
    const INPUTS: &'static [Slot] = &[];
    const OUTPUTS: &'static [Slot] = &[Slot::new("out", "nothing")];

    fn validate(&self, _: &Self::Params) -> Result<(), ParamError> {
        Ok(())
    }

    fn run(&self, p: &Self::Params, _: &Inputs, ctx: &Context) -> Result<Outputs, StageError> {
        let dir = ctx.checkpoints().expect("the engine gives checkpoints");
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("epoch"), p.epochs.to_string()).unwrap();
        if p.fail {
            return Err(StageError::Failed("out of patience".into()));
        }
        let epochs = volgrasp::api::arrow_array::UInt32Array::from(vec![p.epochs]);
        let table = volgrasp::api::TableBuilder::new()
            .column("epochs", epochs)
            .build()?;
        Ok(Outputs::new().with("out", table))
    }
}

#[test]
fn gc_keeps_the_checkpoints_a_rerun_can_resume_and_removes_abandoned_ones() {
    let p = Project::new();
    let registry = Registry::builtin().with(Checkpointing);
    let cache = Cache::open(&p.path("cache")).unwrap();
    let run_with = |params: &str| {
        p.write(
            "p.toml",
            &format!("[stage.train]\nkind = \"test.checkpointing\"\n{params}\n"),
        );
        common::run_here(&p.plan("p.toml", &registry), &cache, 1)
    };
    let checkpoints = || {
        std::fs::read_dir(p.path("cache/checkpoints"))
            .unwrap()
            .count()
    };

    assert!(run_with("fail = true\nepochs = 3").is_err());
    assert_eq!(checkpoints(), 1);
    let kept = cache.gc(false, 1).unwrap();
    assert!(kept.checkpoints.is_empty(), "{kept:?}");
    assert_eq!(
        checkpoints(),
        1,
        "gc removed the checkpoint of an interrupted stage"
    );

    // The stage's params move on and it finishes: the first checkpoint is abandoned.
    run_with("epochs = 4").unwrap();
    assert_eq!(
        checkpoints(),
        1,
        "a finished stage's own checkpoints are removed at once"
    );
    let removed = cache.gc(false, 1).unwrap();
    assert_eq!(removed.checkpoints.len(), 1, "{removed:?}");
    assert_eq!(checkpoints(), 0);
}

#[test]
fn voxels_fills_an_open_mesh_without_leaking_and_names_what_cannot_be_scored() {
    let p = Project::new();
    p.write(
        "p.toml",
        "[stage.objects]\nkind = \"objects\"\nsource = { dir = \"meshes\" }\n\
         [stage.voxels]\nkind = \"voxels\"\nin = { objects = \"objects\" }\nsize = 16\nbox = \"fixed\"\nextent_m = 0.2\n",
    );
    // A 10 cm box without its top face (two triangles fewer than a closed box).
    let corners = (0..8)
        .map(|i| {
            let c = |bit: usize| if i & bit == 0 { -0.05 } else { 0.05 };
            format!("v {} {} {}\n", c(1), c(2), c(4))
        })
        .collect::<String>();
    let faces = "f 1 3 4\nf 1 4 2\nf 1 2 6\nf 1 6 5\nf 1 5 7\nf 1 7 3\nf 2 4 8\nf 2 8 6\nf 3 7 8\nf 3 8 4\n";
    p.write("meshes/boxes/open_box.obj", &format!("{corners}{faces}"));
    // A closed sliver thinner than a voxel: no voxel centre lies inside it.
    let sliver =
        "v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0 0 0.001\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n";
    p.write("meshes/plates/sliver.obj", sliver);
    let r = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("open surfaces") && r.stderr.contains("open_box"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("almost no solid") && r.stderr.contains("sliver"),
        "{}",
        r.stderr
    );
    let show = p.run(&["show", "p.toml", "voxels", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&show.stdout).unwrap();
    let open_box = rows
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["object_id"].as_str().unwrap().contains("open_box"))
        .unwrap();
    // 8³ voxels of 1.25 cm: exactly the box, not columns run out to the top of the grid.
    assert_eq!(open_box["occupied"], 512, "{open_box}");
    // A cached run says the stage's warnings again, briefly.
    let again = p.run(&["run", "p.toml"]);
    assert!(
        again.stderr.contains("warning: [voxels] (cached)")
            && again.stderr.contains("(and 1 more)"),
        "{}",
        again.stderr
    );
}

#[test]
fn a_mesh_in_the_wrong_units_is_named_by_the_scans() {
    let p = Project::new();
    p.write(
        "p.toml",
        "[stage.objects]\nkind = \"objects\"\nsource = { dir = \"meshes\" }\n\
         [stage.scans]\nkind = \"scans\"\nin = { objects = \"objects\" }\nviews = 1\nresolution = [32, 32]\n",
    );
    let tetrahedron = |s: &str| {
        format!("v 0 0 0\nv {s} 0 0\nv 0 {s} 0\nv 0 0 {s}\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    };
    p.write("meshes/parts/metre.obj", &tetrahedron("1.5"));
    p.write("meshes/parts/millimetres.obj", &tetrahedron("0.004"));
    p.write("meshes/parts/right.obj", &tetrahedron("0.1"));
    let r = p.run(&["run", "p.toml"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("larger than the camera's frame") && r.stderr.contains("parts/metre ("),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("fewer than 4 pixels") && r.stderr.contains("parts/millimetres ("),
        "{}",
        r.stderr
    );
    assert!(!r.stderr.contains("parts/right ("), "{}", r.stderr);
}
