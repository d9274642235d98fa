//! The other commands, end to end: show, dag, export, kinds, and the custom-stage example.

mod common;

use common::{Project, SMALL};

#[test]
fn show_prints_schema_rows_and_machine_formats() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let stale = p.run(&["show", "p.toml", "voxels"]);
    assert!(
        stale.stderr.contains("run the pipeline first"),
        "{}",
        stale.stderr
    );
    let status = p.run(&["status", "p.toml"]);
    assert!(status.stdout.contains("(cache "), "{}", status.stdout);
    assert!(
        !p.path("cache").exists(),
        "read-only commands create no cache"
    );
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let table = p.run(&["show", "p.toml", "voxels"]);
    assert!(
        table.stdout.contains("voxels.grids: 6 rows")
            && table.stdout.contains(" by volgrasp 0.")
            && table.stdout.contains("grid: Binary")
            && table.stdout.contains("<512 bytes>"),
        "{}",
        table.stdout
    );
    let csv = p.run(&["show", "p.toml", "split", "--format", "csv"]);
    assert_eq!(csv.stdout.lines().count(), 7);
    assert!(
        csv.stdout.starts_with("object_id,category,split\n"),
        "{}",
        csv.stdout
    );
    let json = p.run(&["show", "p.toml", "scans", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&json.stdout).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 12);
    assert_eq!(rows[0]["pose"].as_array().unwrap().len(), 16);
    let wrong = p.run(&["show", "p.toml", "voxel"]);
    assert!(
        wrong.stderr.contains("did you mean `voxels`?"),
        "{}",
        wrong.stderr
    );
}

#[test]
fn dag_as_text_and_dot() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let text = p.run(&["dag", "p.toml"]);
    assert!(
        text.stdout
            .contains("partials (partials)  [scans ← scans.views, voxels ← voxels.grids]"),
        "{}",
        text.stdout
    );
    let dot = p.run(&["dag", "p.toml", "--format", "dot"]);
    assert!(
        dot.stdout.starts_with("digraph \"small\"")
            && dot.stdout.contains("\"objects\" -> \"scans\""),
        "{}",
        dot.stdout
    );
}

#[test]
fn export_writes_meshes_binvox_and_depth_png() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let object = "brake_clutch_coupling/brake_disc_000";
    for out in ["g.ply", "g.obj", "g.binvox"] {
        let r = p.run(&[
            "export", "p.toml", "voxels", "--object", object, "--out", out,
        ]);
        assert_eq!(r.code, 0, "{}", r.stderr);
        assert!(
            std::fs::metadata(p.path(out)).unwrap().len() > 50,
            "{out} is nearly empty"
        );
    }
    assert!(
        std::fs::read_to_string(p.path("g.ply"))
            .unwrap()
            .starts_with("ply\n")
    );
    let png = p.run(&[
        "export", "p.toml", "scans", "--object", object, "--view", "1", "--out", "d.png",
    ]);
    assert_eq!(png.code, 0, "{}", png.stderr);
    assert_eq!(&std::fs::read(p.path("d.png")).unwrap()[1..4], b"PNG");
    let partial = p.run(&[
        "export", "p.toml", "partials", "--object", object, "--out", "x.ply",
    ]);
    assert!(partial.stderr.contains("--view"), "{}", partial.stderr);
}

#[test]
fn export_of_a_reconstruction_picks_the_view_count_or_names_those_there_are() {
    let p = Project::new();
    let with_reconstruction = format!(
        "{SMALL}\n[stage.partial_input]\nkind = \"partial_input\"\nin = {{ partials = \"partials\", split = \"split\" }}\nviews = [1, 2]\nsubset = [\"train\", \"test\", \"unseen\"]\n"
    );
    p.write("p.toml", &with_reconstruction);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let object = "brake_clutch_coupling/brake_disc_000";
    let export = |extra: &[&str]| {
        let mut args = vec![
            "export",
            "p.toml",
            "partial_input",
            "--object",
            object,
            "--out",
            "r.binvox",
        ];
        args.extend(extra);
        p.run(&args)
    };
    let two = export(&["--view", "2"]);
    assert_eq!(two.code, 0, "{}", two.stderr);
    let one = export(&["--view", "1"]);
    assert_eq!(one.code, 0, "{}", one.stderr);
    assert_ne!(one.stdout, two.stdout, "both wrote the same row");
    let missing = export(&["--view", "99"]);
    assert_ne!(missing.code, 0);
    assert!(
        missing.stderr.contains("no view count 99") && missing.stderr.contains("1, 2"),
        "{}",
        missing.stderr
    );
    let unpicked = export(&[]);
    assert!(
        unpicked.stderr.contains("pick one with --view"),
        "{}",
        unpicked.stderr
    );
}

#[test]
fn kinds_lists_params_with_defaults() {
    let p = Project::new();
    let r = p.run(&["kinds", "scans"]);
    assert!(
        r.stdout.contains("distance_m = 1.6") && r.stdout.contains("in  objects"),
        "{}",
        r.stdout
    );
    assert!(
        r.stdout
            .contains("reads columns object_id, category, vertices, triangles"),
        "{}",
        r.stdout
    );
    let typo = p.run(&["kinds", "scan"]);
    assert_ne!(typo.code, 0);
    assert!(
        typo.stderr.contains("did you mean `scans`"),
        "{}",
        typo.stderr
    );
}

#[test]
fn custom_stage_example_runs_from_a_pipeline_file() {
    let p = Project::new();
    let exe = std::path::Path::new(env!("CARGO_BIN_EXE_volgrasp"))
        .parent()
        .unwrap()
        .join("examples")
        .join("custom_stage");
    if !exe.exists() {
        // `cargo test` builds examples, but not every invocation of it does.
        let built = std::process::Command::new(env!("CARGO"))
            .args(["build", "--example", "custom_stage"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .status()
            .unwrap();
        assert!(
            built.success() && exe.exists(),
            "could not build the custom_stage example"
        );
    }
    let pipeline =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/custom_stage.toml");
    let run = common::finish(
        p.command_with(&exe, &["run", pipeline.to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(
        run.stdout.contains("volume statistics of 6 categories"),
        "{}",
        run.stdout
    );
    let show = common::finish(
        p.command_with(
            &exe,
            &[
                "show",
                pipeline.to_str().unwrap(),
                "stats",
                "--format",
                "csv",
            ],
        )
        .output()
        .unwrap(),
    );
    assert!(
        show.stdout
            .starts_with("category,objects,mean_cm3,max_cm3\n"),
        "{}",
        show.stdout
    );
    // The stock binary does not know the kind, and says which kinds it has.
    let stock = p.run(&["check", pipeline.to_str().unwrap()]);
    assert!(
        stock.stderr.contains("unknown stage kind `volume_stats`"),
        "{}",
        stock.stderr
    );
}

#[test]
fn compare_puts_variants_side_by_side_and_diff_names_what_differs() {
    let p = Project::new();
    let scored = format!(
        "{SMALL}\n[stage.partial_input]\nkind = \"partial_input\"\nin = {{ partials = \"partials\", split = \"split\" }}\nviews = [1, 2]\nsubset = [\"train\", \"test\", \"unseen\"]\n\n[stage.metrics]\nkind = \"metrics\"\nin = {{ reconstructions = [\"partial_input\"], truth = \"voxels\" }}\n"
    );
    p.write("p.toml", &scored);
    assert_eq!(
        p.run(&["run", "p.toml", "--variant", "three_views"]).code,
        0
    );
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);

    let csv = p.run(&["compare", "p.toml", "--format", "csv"]);
    assert_eq!(csv.code, 0, "{}", csv.stderr);
    let lines: Vec<&str> = csv.stdout.lines().collect();
    assert_eq!(lines[0], "kind,name,base,fine,three_views");
    assert!(lines.contains(&"param,scans.views,2,2,3"), "{}", csv.stdout);
    assert!(
        lines.contains(&"param,voxels.size,16,24,16"),
        "{}",
        csv.stdout
    );
    // Headline numbers of what ran; `fine` never did, so its cells are empty.
    let metric = lines
        .iter()
        .find(|l| l.starts_with("metric,metrics: partial_input train 1 iou,"))
        .unwrap_or_else(|| panic!("{}", csv.stdout));
    let cells: Vec<&str> = metric.split(',').collect();
    assert!(
        cells[2].parse::<f64>().is_ok() && cells[4].parse::<f64>().is_ok(),
        "{metric}"
    );
    assert_eq!(cells[3], "", "{metric}");

    let diff = p.run(&["diff", "p.toml", "base", "three_views"]);
    assert_eq!(diff.code, 0, "{}", diff.stderr);
    assert!(diff.stdout.contains("scans.views"), "{}", diff.stdout);
    assert!(!diff.stdout.contains("voxels.size"), "{}", diff.stdout);
    let md = p.run(&[
        "compare",
        "p.toml",
        "--variant",
        "base",
        "--variant",
        "fine",
        "--format",
        "md",
    ]);
    assert!(md.stdout.starts_with("|  | base | fine |"), "{}", md.stdout);
}

#[test]
fn the_shipped_pipelines_check_clean() {
    let p = Project::new();
    for name in ["quickstart", "paper", "ablation"] {
        let file = format!("{}/pipelines/{name}.toml", env!("CARGO_MANIFEST_DIR"));
        let r = p.run(&["check", &file]);
        assert_eq!(r.code, 0, "{name}: {}", r.stderr);
    }
}

#[test]
fn show_gives_the_last_result_of_a_stale_stage_and_says_so() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    p.write("p.toml", &SMALL.replace("views = 2", "views = 4"));
    let stale = p.run(&["show", "p.toml", "scans", "--format", "json"]);
    assert_eq!(stale.code, 0, "{}", stale.stderr);
    assert!(
        stale.stderr.contains("`scans` is stale"),
        "{}",
        stale.stderr
    );
    let rows: serde_json::Value = serde_json::from_str(&stale.stdout).unwrap();
    assert_eq!(
        rows.as_array().unwrap().len(),
        6 * 2,
        "the 2-view scans of the last run"
    );
}

#[test]
fn settings_on_the_command_line_run_as_a_variant_of_their_own_and_are_compared() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let set = p.run(&["run", "p.toml", "-s", "scans.views=3", "--json"]);
    assert_eq!(set.code, 0, "{}", set.stderr);
    let report = set.json();
    assert!(
        report["variant"].as_str().unwrap().starts_with("base+"),
        "{report}"
    );
    // Only what the setting changes runs again.
    assert_eq!(set.state("objects"), "cached");
    assert_eq!(set.state("scans"), "executed");
    // The base run is untouched, and the recorded setting is compared beside it.
    let status = p.run(&["status", "p.toml", "--json"]);
    status.assert_all("fresh");
    let csv = p.run(&["compare", "p.toml", "--format", "csv"]);
    let lines: Vec<&str> = csv.stdout.lines().collect();
    assert_eq!(
        lines[0], "kind,name,base,fine,three_views,base -s scans.views=3",
        "{}",
        csv.stdout
    );
    assert!(
        lines.contains(&"param,scans.views,2,2,3,3"),
        "{}",
        csv.stdout
    );

    // Errors point into the argument, as they point into the file.
    let bad = p.run(&["run", "p.toml", "-s", "voxels.size=big"]);
    assert_ne!(bad.code, 0);
    for text in [
        "command line (-s):1:13",
        "voxels.size=big",
        "expected a non-negative integer",
    ] {
        assert!(bad.stderr.contains(text), "{text}: {}", bad.stderr);
    }
    let unknown = p.run(&["status", "p.toml", "-s", "voxel.size=8"]);
    assert!(
        unknown.stderr.contains("did you mean `voxels`"),
        "{}",
        unknown.stderr
    );
    let bare = p.run(&["run", "p.toml", "-s", "voxels"]);
    assert!(bare.stderr.contains("STAGE.PARAM=VALUE"), "{}", bare.stderr);
}

#[test]
fn a_grid_expands_into_one_variant_per_combination() {
    let p = Project::new();
    p.write(
        "p.toml",
        &format!("{SMALL}\n[grid]\n\"scans.views\" = [1, 2]\n\"voxels.size\" = [8, 16]\n"),
    );
    let check = p.run(&["check", "p.toml"]);
    assert_eq!(check.code, 0, "{}", check.stderr);
    assert!(check.stdout.contains("6 variants"), "{}", check.stdout);
    let run = p.run(&["run", "p.toml", "--variant", "views=1,size=8", "--json"]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let csv = p.run(&["compare", "p.toml", "--format", "csv"]);
    let header = csv.stdout.lines().next().unwrap().to_string();
    assert_eq!(
        header,
        r#"kind,name,base,fine,three_views,"views=1,size=8","views=2,size=8","views=1,size=16","views=2,size=16""#
    );
    p.write("p.toml", &format!("{SMALL}\n[grid]\n\"scans.views\" = 1\n"));
    let bad = p.run(&["check", "p.toml"]);
    assert!(
        bad.stderr.contains("`grid` takes a list of values") && bad.stderr.contains("p.toml:"),
        "{}",
        bad.stderr
    );
}

#[test]
fn path_names_a_fresh_output_file_for_scripts_and_refuses_a_stale_one() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let stale = p.run(&["path", "p.toml", "voxels"]);
    assert_ne!(stale.code, 0);
    assert!(
        stale.stderr.contains("run the pipeline first"),
        "{}",
        stale.stderr
    );
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let path = p.run(&["path", "p.toml", "voxels"]);
    assert_eq!(path.code, 0, "{}", path.stderr);
    let file = std::path::PathBuf::from(path.stdout.trim());
    assert!(
        file.is_file() && file.extension().unwrap() == "arrow",
        "{file:?}"
    );
    let shown = p.run(&["show", "p.toml", "voxels"]);
    assert!(shown.stdout.contains(&file.display().to_string()));
    // `run --json` names the same files.
    let json = p.run(&["run", "p.toml", "--json"]).json();
    let voxels = json["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "voxels")
        .unwrap();
    assert_eq!(
        voxels["outputs"]["grids"].as_str(),
        Some(path.stdout.trim())
    );
    let all = p.run(&["path", "p.toml"]);
    assert!(
        all.stdout.lines().any(|l| l.starts_with("scans.views\t")),
        "{}",
        all.stdout
    );
    let wrong = p.run(&["path", "p.toml", "voxels", "--output", "nope"]);
    assert!(
        wrong
            .stderr
            .contains("has no output `nope` (it has: grids)"),
        "{}",
        wrong.stderr
    );
}

#[test]
fn diff_with_one_variant_compares_its_last_run_with_the_file_now() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let never = p.run(&["diff", "p.toml", "base"]);
    assert!(never.stderr.contains("has not run yet"), "{}", never.stderr);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let same = p.run(&["diff", "p.toml", "base"]);
    assert!(
        same.stdout.contains("no params or headline numbers differ"),
        "{}",
        same.stdout
    );
    p.write("p.toml", &SMALL.replace("views = 2", "views = 4"));
    let csv = p.run(&["diff", "p.toml", "base", "--format", "csv"]);
    assert_eq!(csv.code, 0, "{}", csv.stderr);
    let lines: Vec<&str> = csv.stdout.lines().collect();
    assert_eq!(lines[0], "kind,name,base (last run),base", "{}", csv.stdout);
    assert!(lines.contains(&"param,scans.views,2,4"), "{}", csv.stdout);
}

#[test]
fn show_log_prints_what_a_stage_said_while_it_ran_and_gc_keeps_it_with_the_result() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let log = p.run(&["show", "p.toml", "scans", "--log"]);
    assert_eq!(log.code, 0, "{}", log.stderr);
    for text in [
        "stage `scans` (kind `scans`",
        "params {",
        " s  done",
        "summary: 12 views",
    ] {
        assert!(log.stdout.contains(text), "{text}: {}", log.stdout);
    }
    assert_eq!(p.run(&["gc"]).code, 0);
    let kept = p.run(&["show", "p.toml", "scans", "--log"]);
    assert_eq!(kept.stdout, log.stdout);
}
