//! Every class of bad input gets its own clear error: file, line, column, the line, and a
//! way out. None of them panics (the helper asserts that).

mod common;

use common::{Project, SMALL};

fn check_error(pipeline: &str) -> String {
    let p = Project::new();
    p.write("p.toml", pipeline);
    let r = p.run(&["check", "p.toml"]);
    assert_ne!(r.code, 0, "expected an error for:\n{pipeline}");
    r.stderr
}

#[test]
fn malformed_toml_points_at_the_line() {
    let e = check_error("[pipeline]\nname = \"x\"\n[stage.a\nkind = \"objects\"\n");
    assert!(e.contains("invalid TOML") && e.contains("p.toml:3:"), "{e}");
}

#[test]
fn unknown_param_suggests_the_nearest() {
    let e = check_error(&SMALL.replace("views = 2", "veiws = 2"));
    assert!(e.contains("unknown param `veiws` for stage `scans`"), "{e}");
    assert!(e.contains("did you mean `views`?"), "{e}");
    assert!(e.contains("p.toml:14:1"), "{e}");
    assert!(e.contains("14 | veiws = 2"), "{e}");
}

#[test]
fn mistyped_param_names_the_key_and_the_default() {
    let e = check_error(&SMALL.replace("views = 2", "views = \"two\""));
    assert!(e.contains("invalid param `views` for stage `scans`"), "{e}");
    assert!(e.contains("invalid type: string \"two\""), "{e}");
    assert!(e.contains("the default is 8"), "{e}");
    let e = check_error(&SMALL.replace("views = 2", "views = 0"));
    assert!(e.contains("needs at least one view"), "{e}");
    // In the user's words, not Rust's.
    let e = check_error(&SMALL.replace("views = 2", "views = 2.5"));
    assert!(e.contains("expected a non-negative integer"), "{e}");
    let e = check_error(&SMALL.replace("size = 16", "size = 16\nbox = \"fitted\""));
    assert!(
        e.contains("unknown value `fitted`, expected one of `fixed`, `fit`, `observed`"),
        "{e}"
    );
}

#[test]
fn unknown_kind_and_section_are_named() {
    let e = check_error(&SMALL.replace("kind = \"scans\"", "kind = \"scan\""));
    assert!(
        e.contains("unknown stage kind `scan`") && e.contains("did you mean `scans`?"),
        "{e}"
    );
    let e = check_error(&format!("{SMALL}\n[stages.x]\nkind = \"objects\"\n"));
    assert!(
        e.contains("unknown section `stages`") && e.contains("did you mean `stage`?"),
        "{e}"
    );
}

#[test]
fn missing_and_unknown_inputs() {
    let e = check_error(&SMALL.replace(
        "in = { scans = \"scans\", voxels = \"voxels\" }",
        "in = { scans = \"scans\" }",
    ));
    assert!(
        e.contains("stage `partials` (kind `partials`) needs input `voxels`"),
        "{e}"
    );
    let e = check_error(&SMALL.replace(
        "in = { scans = \"scans\", voxels = \"voxels\" }",
        "in = { scans = \"scan\", voxels = \"voxels\" }",
    ));
    assert!(
        e.contains("names stage `scan`, which does not exist")
            && e.contains("did you mean `scans`?"),
        "{e}"
    );
    let e = check_error(&SMALL.replace(
        "in = { scans = \"scans\", voxels = \"voxels\" }",
        "in = { scans = \"scans.view\", voxels = \"voxels\" }",
    ));
    assert!(
        e.contains("stage `scans` has no output `view`") && e.contains("did you mean `views`?"),
        "{e}"
    );
}

#[test]
fn cycles_are_named_stage_by_stage() {
    let text = "[stage.a]\nkind = \"split\"\nin = { objects = \"b\" }\n\n[stage.b]\nkind = \"split\"\nin = { objects = \"a\" }\n";
    let e = check_error(text);
    assert!(e.contains("stages form a cycle: a → b → a"), "{e}");
}

#[test]
fn variant_that_overrides_nothing() {
    let e = check_error(&SMALL.replace("\"scans.views\" = 3", "\"scans.veiws\" = 3"));
    assert!(
        e.contains("kind `scans` has no param `veiws`") && e.contains("did you mean `views`?"),
        "{e}"
    );
    let e = check_error(&SMALL.replace("\"scans.views\" = 3", "\"scan.views\" = 3"));
    assert!(e.contains("there is no stage `scan`"), "{e}");
    let e = check_error(&SMALL.replace("\"scans.views\" = 3", "\"scans.views\" = \"x\""));
    assert!(e.contains("invalid param `views`"), "{e}");
    let p = Project::new();
    p.write("p.toml", SMALL);
    let r = p.run(&["run", "p.toml", "--variant", "three_view"]);
    assert!(
        r.stderr.contains("no variant `three_view`")
            && r.stderr.contains("did you mean `three_views`?"),
        "{}",
        r.stderr
    );
}

#[test]
fn variants_that_would_run_the_base_are_reported() {
    let e = check_error(&format!("{SMALL}\n[variant.empty]\n"));
    assert!(e.contains("variant `empty` overrides nothing"), "{e}");
    // SMALL's scans already take 2 views: this variant changes nothing.
    let e = check_error(&format!("{SMALL}\n[variant.same]\n\"scans.views\" = 2\n"));
    assert!(
        e.contains("variant `same` sets only values the base"),
        "{e}"
    );
    // Writing a default explicitly changes nothing either.
    let e = check_error(&format!(
        "{SMALL}\n[variant.default]\n\"voxels.margin\" = 0.05\n"
    ));
    assert!(e.contains("variant `default` sets only values"), "{e}");
}

#[test]
fn missing_pipeline_file() {
    let p = Project::new();
    let r = p.run(&["run", "nope.toml"]);
    assert_ne!(r.code, 0);
    assert!(
        r.stderr.contains("nope.toml") && r.stderr.contains("cannot read pipeline file"),
        "{}",
        r.stderr
    );
}

const FOLDER: &str = r#"
[stage.objects]
kind = "objects"
source = { dir = "meshes" }

[stage.voxels]
kind = "voxels"
in = { objects = "objects" }
size = 16
"#;

fn cube_obj(scale: f64) -> String {
    let mut s = String::new();
    for i in 0..8 {
        let c = |b: usize| if i & b == 0 { -scale } else { scale };
        s += &format!("v {} {} {}\n", c(1), c(2), c(4));
    }
    for f in [
        "1 3 4 2", "5 6 8 7", "1 2 6 5", "3 7 8 4", "1 5 7 3", "2 4 8 6",
    ] {
        s += &format!("f {f}\n");
    }
    s
}

#[test]
fn mesh_folder_import_repairs_and_reports_junk() {
    let p = Project::new();
    p.write("p.toml", FOLDER);
    let missing = p.run(&["run", "p.toml"]);
    assert_ne!(missing.code, 0);
    assert!(
        missing.stderr.contains("stage `objects` failed")
            && missing.stderr.contains("meshes` does not exist"),
        "{}",
        missing.stderr
    );

    p.write("meshes/boxes/cube.obj", &cube_obj(0.05));
    p.write(
        "meshes/boxes/junk.obj",
        &(cube_obj(0.04) + "v nan nan nan\nf 1 2 9\nf 1 1 2\n"),
    );
    p.write("meshes/boxes/broken.off", "OFF\n3 1 0\n0 0 0\n1 zz 0\n");
    p.write("meshes/boxes/empty.stl", "solid x\nendsolid x\n");
    let r = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(
        r.stderr.contains("broken.off") && r.stderr.contains("skipped"),
        "{}",
        r.stderr
    );
    assert!(
        r.stderr.contains("junk.obj") && r.stderr.contains("1 non-finite vertices"),
        "{}",
        r.stderr
    );
    let show = p.run(&["show", "p.toml", "voxels", "--format", "json"]);
    let rows: serde_json::Value = serde_json::from_str(&show.stdout).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["category"], "boxes");

    // Editing a mesh file changes the key: the folder's content is an input.
    p.write("meshes/boxes/cube.obj", &cube_obj(0.06));
    let again = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(again.state("objects"), "executed");

    // strict = true turns a skipped file into an error naming it.
    p.write(
        "p.toml",
        &FOLDER.replace(
            "source = { dir = \"meshes\" }",
            "source = { dir = \"meshes\" }\nstrict = true",
        ),
    );
    let strict = p.run(&["run", "p.toml"]);
    assert_ne!(strict.code, 0);
    assert!(strict.stderr.contains("broken.off"), "{}", strict.stderr);
}

#[test]
fn an_input_wired_to_a_table_without_its_columns_is_refused_before_a_run() {
    let wired = |truth: &str| {
        format!(
            "{SMALL}\n[stage.partial_input]\nkind = \"partial_input\"\nin = {{ partials = \"partials\", split = \"split\" }}\n\n[stage.metrics]\nkind = \"metrics\"\nin = {{ reconstructions = [\"partial_input\"], truth = \"{truth}\" }}\n"
        )
    };
    let e = check_error(&wired("scans"));
    for text in [
        "input `truth` of stage `metrics` reads columns `size`",
        "that `scans.views` (kind `scans`) does not have",
        "p.toml:",
        "truth = \"scans\"",
        "the `grids` table of a `voxels` stage",
    ] {
        assert!(e.contains(text), "{text}: {e}");
    }
    let p = Project::new();
    p.write("p.toml", &wired("voxels"));
    let ok = p.run(&["check", "p.toml"]);
    assert_eq!(ok.code, 0, "{}", ok.stderr);
}
