//! The downstream stages end to end: the knowledge base and retrieval (held-out objects,
//! rescanned from a few partial views, retrieve their own class far above chance), and the
//! classical reconstructions with the paper's metrics.

mod common;

use common::{Project, RECONSTRUCTION};

const PIPELINE: &str = r#"
[pipeline]
name = "retrieval"
seed = 11

[stage.kb]
kind = "kb"
per_class = 3
segments = 16
points = 512
holdout = 0.34

[stage.scans]
kind = "scans"
in = { objects = "kb.queries" }
views = 4
resolution = [64, 64]
elevation_deg = 30.0

[stage.voxels]
kind = "voxels"
in = { objects = "kb.queries" }

[stage.partials]
kind = "partials"
in = { scans = "scans", voxels = "voxels" }

[stage.retrieve]
kind = "retrieve"
in = { queries = "partials", kb = "kb", grasps = "kb.grasps" }
points = 512
icp_iterations = 5
"#;

#[test]
fn held_out_rescanned_objects_retrieve_their_class() {
    let p = Project::new();
    p.write("p.toml", PIPELINE);
    let run = p.run(&["run", "p.toml"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let accuracy = p.run(&[
        "show", "p.toml", "retrieve", "--output", "accuracy", "--format", "json",
    ]);
    let rows: serde_json::Value = serde_json::from_str(&accuracy.stdout).unwrap();
    let all = rows
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["class"] == "all")
        .expect("a pooled row");
    let (top1, chance) = (
        all["top1"].as_f64().unwrap(),
        all["chance_top1"].as_f64().unwrap(),
    );
    assert_eq!(all["queries"], 12);
    assert!(
        top1 >= 3.0 * chance && top1 >= 0.5,
        "top-1 {top1} against chance {chance}"
    );

    let matches = p.run(&["show", "p.toml", "retrieve", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&matches.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert!(
        rows.iter()
            .all(|r| r["chamfer"].as_f64().unwrap() > 0.0
                && r["palm"].as_array().unwrap().len() == 16)
    );
    // Only knowledge-base objects that offer a task are candidates for it.
    let press: Vec<&str> = rows
        .iter()
        .filter(|r| r["task"] == "press")
        .map(|r| r["kb_class"].as_str().unwrap())
        .collect();
    assert!(
        !press.is_empty()
            && press
                .iter()
                .all(|c| ["scissors", "spray", "drill"].contains(c)),
        "{press:?}"
    );
}

#[test]
fn a_user_download_is_read_with_its_broken_files_reported() {
    let p = Project::new();
    let good = r#"{"rhand_mesh": ["v 0 0 0\n"], "dofs": [0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0], "rhand_trans": [0, 0, 50], "rhand_quat": [1, 0, 0, 0],
        "object_mesh": ["v 0 0 0 4\n", "v 0.1 0 0 4\n", "v 0 0.1 0 4\n", "v 0 0 0.1 4\n", "f 1 3 2\n", "f 1 2 4\n", "f 1 4 3\n", "f 2 3 4\n"],
        "trans_obj": [0,0,0], "quat_obj": [1,0,0,0], "afford_name": "Lift", "class_name": "box"}"#;
    for k in 0..3 {
        p.write(&format!("dl/AffordPose/box/b{k}/b{k}_Lift/1.json"), good);
    }
    p.write("dl/AffordPose/box/b0/b0_Lift/2.json", "{\"rhand_mesh\": [");
    p.write(
        "p.toml",
        "[stage.kb]\nkind = \"kb\"\nsource = { dir = \"dl\" }\nholdout = 0.0\n",
    );
    let run = p.run(&["run", "p.toml"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(
        run.stderr.contains("b0_Lift/2.json") && run.stderr.contains("not valid JSON"),
        "{}",
        run.stderr
    );
    assert!(
        run.stdout
            .contains("3 objects in 1 classes indexed with 3 grasps")
            && run.stdout.contains("1 files skipped"),
        "{}",
        run.stdout
    );
    p.write(
        "p.toml",
        "[stage.kb]\nkind = \"kb\"\nsource = { dir = \"dl\" }\nholdout = 0.0\nstrict = true\n",
    );
    let strict = p.run(&["run", "p.toml"]);
    assert_ne!(strict.code, 0);
    assert!(strict.stderr.contains("2.json"), "{}", strict.stderr);
    p.write(
        "p.toml",
        "[stage.kb]\nkind = \"kb\"\nsource = { dir = \"nowhere\" }\n",
    );
    let missing = p.run(&["run", "p.toml"]);
    assert!(
        missing.stderr.contains("nowhere") && missing.stderr.contains("<object_id>_<Affordance>"),
        "{}",
        missing.stderr
    );
}

#[test]
fn baselines_and_metrics_follow_the_paper_definitions() {
    let p = Project::new();
    p.write("p.toml", RECONSTRUCTION);
    let run = p.run(&["run", "p.toml"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let rows = p.run(&["show", "p.toml", "metrics", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&rows.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    // 5 validation + 5 test + 3 unseen objects, 3 methods, view counts 1, 2, 4 (9 is more
    // than was scanned).
    assert_eq!(rows.len(), 13 * 3 * 3);
    // Washers a few millimetres thick fill almost no voxel of the fixed 1 cm grid: they
    // cannot be scored (NaN, shown as null), and the report says they were left out.
    let scored: Vec<&serde_json::Value> = rows.iter().filter(|r| !r["iou"].is_null()).collect();
    assert!(
        scored.len() >= rows.len() / 2,
        "{} of {} scored",
        scored.len(),
        rows.len()
    );
    if scored.len() < rows.len() {
        assert!(
            run.stdout.contains("left out of every mean"),
            "{}",
            run.stdout
        );
    }
    for r in &scored {
        let (iou, hr, acc) = (
            r["iou"].as_f64().unwrap(),
            r["hit_rate"].as_f64().unwrap(),
            r["accuracy"].as_f64().unwrap(),
        );
        assert!((iou - (hr + acc - 1.0)).abs() < 1e-12, "{r}");
        for key in ["method", "category", "views", "volume_cm3", "volume_error"] {
            assert!(r.get(key).is_some(), "{key} missing in {r}");
        }
    }
    let methods: std::collections::BTreeSet<&str> =
        rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods.into_iter().collect::<Vec<_>>(),
        vec!["partial_input", "rgan", "space_carving"]
    );
    // Every row names its split, and `by_category` pools each split's categories as `all`.
    for r in rows {
        let unseen = r["category"] == "fasteners";
        let split = r["split"].as_str().unwrap();
        assert!(
            if unseen {
                split == "unseen"
            } else {
                split == "test" || split == "validation"
            },
            "{r}"
        );
    }
    let means = p.run(&[
        "show",
        "p.toml",
        "metrics",
        "--output",
        "by_category",
        "--format",
        "json",
    ]);
    let means: serde_json::Value = serde_json::from_str(&means.stdout).unwrap();
    let pooled = means
        .as_array()
        .unwrap()
        .iter()
        .find(|m| {
            m["method"] == "rgan"
                && m["split"] == "test"
                && m["category"] == "all"
                && m["views"] == 2
        })
        .expect("a pooled row for the R-GAN's test objects at 2 views");
    let test_ious: Vec<f64> = scored
        .iter()
        .filter(|r| r["method"] == "rgan" && r["split"] == "test" && r["views"] == 2)
        .map(|r| r["iou"].as_f64().unwrap())
        .collect();
    assert_eq!(pooled["objects"], test_ious.len());
    let mean = test_ious.iter().sum::<f64>() / test_ious.len() as f64;
    assert!(
        (pooled["iou"].as_f64().unwrap() - mean).abs() < 1e-12,
        "{pooled}"
    );
    // The report ends with the table in the shape of the paper's Table I, at the largest
    // view count reconstructed since none has the default 5.
    assert!(
        run.stdout.contains("IoU % at 4 views") && run.stdout.contains("mean (test)"),
        "{}",
        run.stdout
    );

    // Only the learned method has probabilities, hence a best threshold of the four,
    // chosen on the validation objects: one per view count, whatever the split.
    for r in &scored {
        let best = r["best_threshold"].as_f64();
        if r["method"] == "rgan" {
            assert!([0.2, 0.3, 0.4, 0.5].contains(&best.unwrap()), "{r}");
            assert!(r["iou_best_threshold"].as_f64().unwrap().is_finite(), "{r}");
        } else {
            assert!(best.is_none_or(f64::is_nan), "{r}");
        }
    }
    let log = p.run(&[
        "show", "p.toml", "train", "--output", "log", "--format", "json",
    ]);
    let log: serde_json::Value = serde_json::from_str(&log.stdout).unwrap();
    assert_eq!(log.as_array().unwrap().len(), 2, "one row per epoch: {log}");

    // The threshold is the metrics' own: changing it reruns nothing upstream.
    p.write(
        "p.toml",
        &RECONSTRUCTION.replace(
            "truth = \"voxels\" }\n",
            "truth = \"voxels\" }\nthreshold = 0.3\n",
        ),
    );
    let rerun = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(rerun.code, 0, "{}", rerun.stderr);
    assert_eq!(rerun.state("metrics"), "executed");
    assert_eq!(rerun.state("train"), "cached");
    assert_eq!(rerun.state("rgan"), "cached");
    // Carving keeps what it never sees: it misses little of the solid.
    let carving: Vec<f64> = scored
        .iter()
        .filter(|r| r["method"] == "space_carving")
        .map(|r| r["hit_rate"].as_f64().unwrap())
        .collect();
    assert!(
        carving.iter().sum::<f64>() / carving.len() as f64 > 0.9,
        "{carving:?}"
    );

    // Views that also show their free space (the `free` grids of `partials`), and the
    // pooled observations, train and reconstruct end to end; only what follows the
    // training reruns.
    p.write(
        "p.toml",
        &RECONSTRUCTION.replace(
            "max_views = 3\n",
            "max_views = 3\nfree_space = true\nobservations = true\n",
        ),
    );
    let free = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(free.code, 0, "{}", free.stderr);
    assert_eq!(free.state("partials"), "cached");
    assert_eq!(free.state("train"), "executed");
    assert_eq!(free.state("rgan"), "executed");
    let rows = p.run(&["show", "p.toml", "metrics", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&rows.stdout).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 13 * 3 * 3);

    // A list where one table is expected is an error naming the slot.
    p.write(
        "p.toml",
        &RECONSTRUCTION.replace("truth = \"voxels\"", "truth = [\"voxels\"]"),
    );
    let e = p.run(&["check", "p.toml"]);
    assert!(
        e.stderr
            .contains("input `truth` of kind `metrics` takes one table, not a list"),
        "{}",
        e.stderr
    );
}

/// Retrieval from the true volume and from a space-carving reconstruction (one view count
/// chosen from the reconstructions table), then grasp trials of both and the random floor.
const GRASPING: &str = r#"
[stage.split]
kind = "split"
in = { objects = "kb.queries" }
test_fraction = 1.0
unseen = []

[stage.carving]
kind = "space_carving"
in = { scans = "scans", voxels = "voxels", split = "split" }
views = [2, 4]
subset = ["test"]

[stage.retrieve_truth]
kind = "retrieve"
in = { queries = "voxels", kb = "kb", grasps = "kb.grasps" }
points = 512
icp_iterations = 5
top_k = 1

[stage.retrieve_carving]
kind = "retrieve"
in = { queries = "carving", kb = "kb", grasps = "kb.grasps" }
points = 512
icp_iterations = 5
top_k = 1
views = 4

[stage.refine]
kind = "grasp.train"
in = { objects = "kb.queries", parts = "kb.parts", matches = "retrieve_carving", split = "split" }
subset = ["test"]
tasks = ["lift"]
episodes = 16
ppo = { envs = 4, steps_per_env = 2, minibatch = 4, epochs = 1, hidden = 8 }

[stage.grasp]
kind = "grasp.eval"
in = { objects = "kb.queries", parts = "kb.parts", matches = ["retrieve_truth", "retrieve_carving"], policies = ["refine"] }
methods = ["ground_truth", "space_carving"]
refine = "space_carving"
trials = 2
tasks = ["lift", "wrap_grasp"]
"#;

#[test]
fn retrieved_grasps_are_tried_and_scored_with_intervals_reproducibly() {
    let p = Project::new();
    p.write("p.toml", &format!("{PIPELINE}{GRASPING}"));
    let r = p.run(&["run", "p.toml", "--json", "--jobs", "1"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let show = p.run(&["show", "p.toml", "grasp", "--format", "json"]);
    let rows: Vec<serde_json::Value> = serde_json::from_str(&show.stdout).unwrap();
    let methods: std::collections::BTreeSet<&str> =
        rows.iter().map(|r| r["method"].as_str().unwrap()).collect();
    assert_eq!(
        methods,
        [
            "ground_truth",
            "random",
            "space_carving",
            "space_carving+ppo"
        ]
        .into_iter()
        .collect()
    );
    // The policy refines lift grasps only: it was trained for lift alone.
    let refined: Vec<&str> = rows
        .iter()
        .filter(|r| r["method"] == "space_carving+ppo")
        .map(|r| r["task"].as_str().unwrap())
        .collect();
    assert_eq!(refined, ["lift", "all"]);
    let log = p.run(&[
        "show", "p.toml", "refine", "--output", "log", "--format", "json",
    ]);
    let log: Vec<serde_json::Value> = serde_json::from_str(&log.stdout).unwrap();
    assert_eq!(log.len(), 2, "16 episodes in updates of 8: {log:?}");
    for row in &rows {
        let (rate, lo, hi) = (
            row["rate"].as_f64().unwrap(),
            row["ci_low"].as_f64().unwrap(),
            row["ci_high"].as_f64().unwrap(),
        );
        assert!(lo <= rate && rate <= hi && hi - lo > 0.0, "{row}");
    }
    // Every method is tried on the same objects, the same number of times.
    let all: Vec<u64> = rows
        .iter()
        .filter(|r| r["task"] == "all" && r["method"] != "space_carving+ppo")
        .map(|r| r["trials"].as_u64().unwrap())
        .collect();
    assert!(
        all.len() == 3 && all.iter().all(|&n| n == all[0] && n > 0),
        "{rows:?}"
    );

    // The same seed gives the same trial bytes with more jobs and in another cache.
    let trials = |cache: &str| {
        let show = p.run(&[
            "--cache", cache, "show", "p.toml", "grasp", "--output", "trials",
        ]);
        show.stdout
            .lines()
            .next()
            .and_then(|l| l.rsplit(' ').next())
            .map(|f| std::fs::read(p.dir.path().join(f)).unwrap())
            .unwrap()
    };
    let again = p.run(&["--cache", "other", "run", "p.toml", "--jobs", "3"]);
    assert_eq!(again.code, 0, "{}", again.stderr);
    assert_eq!(trials("cache"), trials("other"));
    let policies = |cache: &str| {
        p.run(&[
            "--cache", cache, "show", "p.toml", "refine", "--format", "csv",
        ])
        .stdout
    };
    assert_eq!(policies("cache"), policies("other"));

    // A tried grasp, for a robot and to look at.
    let grasps = p.run(&[
        "show", "p.toml", "grasp", "--output", "grasps", "--format", "json",
    ]);
    let grasps: Vec<serde_json::Value> = serde_json::from_str(&grasps.stdout).unwrap();
    let object = grasps[0]["object_id"].as_str().unwrap();
    let args = |out: &str| {
        p.run(&[
            "export",
            "p.toml",
            "grasp",
            "--object",
            object,
            "--task",
            "lift",
            "--method",
            "space_carving",
            "--out",
            out,
        ])
    };
    let json = args("g.json");
    assert_eq!(json.code, 0, "{}", json.stderr);
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.path("g.json")).unwrap()).unwrap();
    assert_eq!(doc["joints"].as_object().unwrap().len(), 8);
    assert!(
        doc["joints"]["thumb_3"].is_number() && doc["palm_pose"][3][3] == 1.0,
        "{doc}"
    );
    let obj = args("g.obj");
    assert_eq!(obj.code, 0, "{}", obj.stderr);
    let faces = std::fs::read_to_string(p.path("g.obj"))
        .unwrap()
        .lines()
        .filter(|l| l.starts_with("f "))
        .count();
    assert!(
        faces > 300,
        "the hand alone has 300 faces, with the object more: {faces}"
    );
    let no_method = p.run(&[
        "export", "p.toml", "grasp", "--object", object, "--out", "x.json",
    ]);
    assert!(
        no_method.stderr.contains("--task and --method"),
        "{}",
        no_method.stderr
    );

    // A reconstructions table must be narrowed to one view count.
    p.write(
        "bad.toml",
        &format!("{PIPELINE}{GRASPING}").replace("top_k = 1\nviews = 4\n", "top_k = 1\n"),
    );
    let bad = p.run(&["run", "bad.toml"]);
    assert_ne!(bad.code, 0);
    assert!(
        bad.stderr.contains("several values of `views` (2, 4)")
            && bad.stderr.contains("retrieve_carving"),
        "{}",
        bad.stderr
    );
    // One method name per matches table.
    p.write(
        "bad.toml",
        &format!("{PIPELINE}{GRASPING}")
            .replace(
                "methods = [\"ground_truth\", \"space_carving\"]",
                "methods = [\"ground_truth\"]",
            )
            .replace("refine = \"space_carving\"\n", ""),
    );
    let bad = p.run(&["run", "bad.toml"]);
    assert_ne!(bad.code, 0);
    assert!(
        bad.stderr
            .contains("names 1 methods but `matches` has 2 tables"),
        "{}",
        bad.stderr
    );
}

/// An interrupted `grasp.train` resumes at the first task it had not finished, and the
/// result is the one an uninterrupted run computes.
#[test]
fn grasp_training_resumes_from_the_tasks_it_finished() {
    let p = Project::new();
    let pipeline = format!("{PIPELINE}{GRASPING}").replace(
        "tasks = [\"lift\"]\nepisodes = 16",
        "tasks = [\"lift\", \"wrap_grasp\"]\nepisodes = 16",
    );
    p.write("p.toml", &pipeline);
    let whole = p.run(&["--cache", "a", "run", "p.toml", "refine", "--json"]);
    assert_eq!(whole.code, 0, "{}", whole.stderr);
    let key = whole.key("refine");
    let show = |cache: &str, output: &str| -> Vec<serde_json::Value> {
        let r = p.run(&[
            "--cache", cache, "show", "p.toml", "refine", "--output", output, "--format", "json",
        ]);
        serde_json::from_str(&r.stdout).unwrap()
    };
    let (policies, log) = (show("a", "policies"), show("a", "log"));

    // What an interruption after the first task leaves: that task's policy and log.
    let lift = serde_json::json!([{
        "task": "lift",
        "parameters": policies[0]["parameters"],
        "log": log.iter().filter(|l| l["task"] == "lift")
            .map(|l| serde_json::json!([l["update"], l["episodes"], l["success"]]))
            .collect::<Vec<_>>(),
    }]);
    assert_eq!(policies[0]["task"], "lift");
    let mut bytes = serde_json::to_vec(&lift).unwrap();
    let hash = *blake3::hash(&bytes).as_bytes();
    bytes.extend_from_slice(&hash);
    assert_eq!(p.run(&["--cache", "b", "run", "p.toml", "kb"]).code, 0);
    let dir = p.path("b/checkpoints").join(&key);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("policies.json"), &bytes).unwrap();

    let resumed = p.run(&["--cache", "b", "run", "p.toml", "refine"]);
    assert_eq!(resumed.code, 0, "{}", resumed.stderr);
    assert!(
        resumed
            .stderr
            .contains("lift: trained before the interruption"),
        "{}",
        resumed.stderr
    );
    assert_eq!(show("b", "policies"), policies);
    assert_eq!(show("b", "log"), log);
    assert!(
        !dir.exists(),
        "the checkpoint is removed once the outputs are stored"
    );
}

/// A `grasp.train` killed in the middle of a task resumes after the last update it
/// finished, and ends with the policies and log of a run that was never interrupted.
#[test]
fn grasp_training_resumes_within_a_task_after_a_kill() {
    let p = Project::new();
    let pipeline = format!("{PIPELINE}{GRASPING}").replace("episodes = 16", "episodes = 48");
    p.write("p.toml", &pipeline);
    let whole = p.run(&["--cache", "a", "run", "p.toml", "refine", "--json"]);
    assert_eq!(whole.code, 0, "{}", whole.stderr);
    let checkpoint = p
        .path("b/checkpoints")
        .join(whole.key("refine"))
        .join("ppo-lift.ckpt");
    assert_eq!(p.run(&["--cache", "b", "run", "p.toml", "kb"]).code, 0);

    let mut run = p
        .command(&["--cache", "b", "run", "p.toml", "refine"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let written = (0..3000).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(10));
        checkpoint.exists()
    });
    run.kill().unwrap();
    run.wait().unwrap();
    assert!(
        written && checkpoint.exists(),
        "no update was checkpointed before the kill"
    );

    let resumed = p.run(&["--cache", "b", "run", "p.toml", "refine"]);
    assert_eq!(resumed.code, 0, "{}", resumed.stderr);
    assert!(
        resumed.stderr.contains("lift: resumed after update"),
        "{}",
        resumed.stderr
    );
    let show = |cache: &str, output: &str| {
        let r = p.run(&[
            "--cache", cache, "show", "p.toml", "refine", "--output", output, "--format", "json",
        ]);
        serde_json::from_str::<serde_json::Value>(&r.stdout).unwrap()
    };
    assert_eq!(show("b", "policies"), show("a", "policies"));
    assert_eq!(show("b", "log"), show("a", "log"));
}
