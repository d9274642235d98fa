//! The Slurm executor on a real single-node cluster (`.ci/start-slurm` starts one on this
//! machine): a sweep whose heavy stages run as jobs gives the bytes of a local run, a
//! failing job says why, and Ctrl-C cancels the jobs. Ignored unless asked for:
//! `.ci/start-slurm && cargo test --test slurm -- --ignored`.

mod common;

use common::{Project, SMALL};

/// SMALL with `scans` and `voxels` as jobs (independent, so two at once) and a variant.
fn pipeline() -> String {
    SMALL
        .replace(
            "[stage.scans]\nkind = \"scans\"\n",
            "[stage.scans]\nkind = \"scans\"\nresources = { job = true, cpus = 1, memory_gb = 1.0, time_minutes = 10 }\n",
        )
        .replace(
            "[stage.voxels]\nkind = \"voxels\"\n",
            "[stage.voxels]\nkind = \"voxels\"\nresources = { job = true, cpus = 1, memory_gb = 1.0 }\n",
        )
}

/// Whether Slurm still lists job `id`.
fn listed(id: &str) -> bool {
    let out = std::process::Command::new("squeue")
        .args(["-h", "-j", id, "-o", "%i"])
        .output()
        .expect("squeue");
    out.status.success() && !String::from_utf8_lossy(&out.stdout).trim().is_empty()
}

#[test]
#[ignore = "needs a Slurm cluster: run .ci/start-slurm, then cargo test --test slurm -- --ignored"]
fn a_sweep_on_slurm_gives_the_bytes_of_a_local_run() {
    let p = Project::new();
    p.write("p.toml", &pipeline());
    let sweep = p.run(&["--cache", "s", "--executor", "slurm", "sweep", "p.toml"]);
    assert_eq!(sweep.code, 0, "{}", sweep.stderr);
    // Heavy stages went to Slurm, two at once; light ones ran here.
    assert!(
        sweep.stderr.contains("[scans] submitted"),
        "{}",
        sweep.stderr
    );
    assert!(
        sweep.stderr.contains("[voxels] submitted"),
        "{}",
        sweep.stderr
    );
    assert!(
        !sweep.stderr.contains("[objects] submitted"),
        "{}",
        sweep.stderr
    );
    assert_eq!(p.run(&["--cache", "l", "sweep", "p.toml"]).code, 0);
    for variant in ["base", "three_views", "fine"] {
        for stage in ["scans", "voxels", "partials"] {
            let path = |cache: &str| {
                let r = p.run(&[
                    "--cache",
                    cache,
                    "path",
                    "p.toml",
                    stage,
                    "--variant",
                    variant,
                ]);
                assert_eq!(r.code, 0, "{}", r.stderr);
                let file = std::path::PathBuf::from(r.stdout.trim());
                file.file_name().unwrap().to_owned()
            };
            assert_eq!(path("s"), path("l"), "{variant} {stage}");
        }
    }
    // A rerun resubmits nothing.
    let again = p.run(&[
        "--cache",
        "s",
        "--executor",
        "slurm",
        "run",
        "p.toml",
        "--json",
    ]);
    again.assert_all("cached");
}

#[test]
#[ignore = "needs a Slurm cluster: run .ci/start-slurm, then cargo test --test slurm -- --ignored"]
fn a_failing_job_says_why_and_a_cancelled_run_cancels_its_jobs() {
    let p = Project::new();
    p.write("broken/parts/a.obj", "not a mesh\n");
    p.write(
        "f.toml",
        "[pipeline]\nname = \"failing\"\n\n[executor]\nkind = \"slurm\"\n\n[stage.objects]\nkind = \"objects\"\nsource = { dir = \"broken\" }\nstrict = true\nresources = { job = true }\n",
    );
    // The pipeline's [executor] table chooses Slurm.
    let failed = p.run(&["--cache", "c", "run", "f.toml"]);
    assert_ne!(failed.code, 0);
    assert!(
        failed.stderr.contains("ended without a result"),
        "{}",
        failed.stderr
    );
    // The worker's own error, from the end of its log.
    assert!(failed.stderr.contains("a.obj"), "{}", failed.stderr);

    // Scans big enough to still be running when the run is interrupted.
    p.write(
        "long.toml",
        &pipeline()
            .replace(
                "views = 2\nresolution = [48, 48]",
                "views = 125\nresolution = [512, 512]",
            )
            .replace("per_category = 1", "per_category = 8"),
    );
    let run = p
        .command(&["--cache", "c", "--executor", "slurm", "run", "long.toml"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let running = (0..150).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(200));
        let status = p.run(&["--cache", "c", "--executor", "slurm", "status", "long.toml"]);
        status.stdout.contains("is RUNNING")
    });
    assert!(running, "no job of the run started");
    let kill = std::process::Command::new("kill")
        .args(["-INT", &run.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let ran = common::finish(run.wait_with_output().unwrap());
    assert_ne!(ran.code, 0);
    assert!(ran.stderr.contains("cancelled Slurm job"), "{}", ran.stderr);
    let jobs: Vec<&str> = ran
        .stderr
        .split("as Slurm job ")
        .skip(1)
        .filter_map(|rest| rest.split_whitespace().next())
        .collect();
    assert!(!jobs.is_empty(), "{}", ran.stderr);
    let gone = (0..50).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(200));
        jobs.iter().all(|id| !listed(id))
    });
    assert!(gone, "jobs {jobs:?} are still listed");
}

#[test]
fn bad_resources_are_named_and_resources_change_no_key() {
    let p = Project::new();
    p.write(
        "p.toml",
        &SMALL.replace(
            "[stage.scans]\nkind = \"scans\"\n",
            "[stage.scans]\nkind = \"scans\"\nresources = { cpu = 2 }\n",
        ),
    );
    let bad = p.run(&["check", "p.toml"]);
    assert_ne!(bad.code, 0);
    for needle in ["p.toml:", "`resources` of stage `scans`", "cpu"] {
        assert!(bad.stderr.contains(needle), "{needle}: {}", bad.stderr);
    }
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    p.write("p.toml", &pipeline());
    p.run(&["status", "p.toml", "--json"]).assert_all("fresh");
}

#[test]
fn variants_set_resources_and_the_executor_table_chooses_where_stages_compute() {
    use std::path::Path;
    use volgrasp::Registry;
    use volgrasp::executor::ExecutorKind;
    use volgrasp::pipeline::PipelineFile;

    let text = pipeline().replace(
        "[variant.three_views]",
        "[executor]\nkind = \"slurm\"\n\n[variant.big]\n\"scans.views\" = 4\n\"scans.resources.cpus\" = 8\n\"voxels.resources\" = { memory_gb = 6.0, gpus = 1 }\n\n[variant.three_views]",
    );
    let registry = Registry::builtin();
    let file = PipelineFile::parse(Path::new("p.toml"), text.clone()).unwrap();
    file.check(&registry).unwrap();
    assert_eq!(file.executor, Some(ExecutorKind::Slurm));
    let resources = |variant: Option<&str>, stage: &str| {
        let plan = file.plan(&registry, variant).unwrap();
        plan.stages
            .iter()
            .find(|s| s.name == stage)
            .unwrap()
            .resources
    };
    let (base, big) = (resources(None, "scans"), resources(Some("big"), "scans"));
    assert_eq!((base.cpus, big.cpus), (1, 8));
    assert_eq!(
        big.time_minutes, 10,
        "the stage's own resources stay under the variant's"
    );
    let voxels = resources(Some("big"), "voxels");
    assert_eq!((voxels.memory_gb, voxels.gpus, voxels.cpus), (6.0, 1, 1));

    // A bad value names the variant's line; a bad executor kind names its own.
    let bad = text.replace(
        "\"scans.resources.cpus\" = 8",
        "\"scans.resources.cpus\" = 0",
    );
    let e = PipelineFile::parse(Path::new("p.toml"), bad)
        .unwrap()
        .check(&registry);
    let e = e.unwrap_err().to_string();
    assert!(
        e.contains("`resources` of stage `scans`") && e.contains("resources.cpus\" = 0"),
        "{e}"
    );
    let bad = text.replace("kind = \"slurm\"", "kind = \"slurn\"");
    let e = PipelineFile::parse(Path::new("p.toml"), bad)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("neither \"local\" nor \"slurm\"") && e.contains("p.toml:"),
        "{e}"
    );

    // The command line wins over the table: this runs here, with no cluster.
    let p = Project::new();
    p.write("p.toml", &text);
    let local = p.run(&["--executor", "local", "run", "p.toml"]);
    assert_eq!(local.code, 0, "{}", local.stderr);
    assert!(!local.stderr.contains("Slurm job"), "{}", local.stderr);
}
