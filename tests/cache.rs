//! The cache's promises, end to end: incremental reruns, early cutoff, sweeps, determinism,
//! corruption, crashes and concurrent runs.

mod common;

use common::{Project, SMALL, finish};

fn edit(project: &Project, from: &str, to: &str) {
    let path = project.path("p.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains(from), "pipeline has no `{from}`");
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
}

#[test]
fn reruns_execute_exactly_what_changed() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let first = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(first.code, 0, "{}", first.stderr);
    first.assert_all("executed");

    let second = p.run(&["run", "p.toml", "--json"]);
    second.assert_all("cached");

    // Writing a default explicitly changes no key.
    edit(
        &p,
        "size = 16",
        "size = 16\nextent_m = 0.32\nbox = \"fixed\"",
    );
    let explicit = p.run(&["run", "p.toml", "--json"]);
    explicit.assert_all("cached");

    // One param: that stage and its descendants, nothing else.
    edit(&p, "views = 2", "views = 4");
    let status = p.run(&["status", "p.toml", "--json"]);
    assert_eq!(status.state("scans"), "stale");
    let reasons = status.json()["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "scans")
        .unwrap()["reasons"]
        .to_string();
    assert!(
        reasons.contains("param `views` changed from 2 to 4"),
        "{reasons}"
    );
    let changed = p.run(&["run", "p.toml", "--json"]);
    for (stage, state) in changed.states() {
        let expected = if stage == "scans" || stage == "partials" {
            "executed"
        } else {
            "cached"
        };
        assert_eq!(state, expected, "{stage}");
    }

    // A param that leaves the output bytes unchanged stops there (early cutoff).
    edit(&p, "keep_depth = true", "keep_depth = true\nnear_m = 0.1");
    let cutoff = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(cutoff.state("scans"), "executed");
    assert_eq!(cutoff.state("partials"), "cached");
}

#[test]
fn sweep_computes_each_distinct_stage_once() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let sweep = p.run(&["sweep", "p.toml", "--json"]);
    assert_eq!(sweep.code, 0, "{}", sweep.stderr);
    let runs = sweep.json();
    let runs = runs.as_array().unwrap();
    assert_eq!(runs.len(), 3);
    let mut keys = std::collections::BTreeSet::new();
    let mut executed = 0;
    for run in runs {
        for s in run["stages"].as_array().unwrap() {
            keys.insert(s["key"].as_str().unwrap().to_string());
            executed += (s["state"] == "executed") as usize;
        }
    }
    assert_eq!(executed, keys.len());
    // base: 5 stages; three_views: new scans + partials; fine: new voxels + partials.
    assert_eq!(keys.len(), 9);
}

fn artifact_names(p: &Project, cache: &str) -> Vec<String> {
    let mut names = Vec::new();
    for dir in std::fs::read_dir(p.path(cache).join("artifacts")).unwrap() {
        for f in std::fs::read_dir(dir.unwrap().path()).unwrap() {
            names.push(f.unwrap().file_name().to_string_lossy().into_owned());
        }
    }
    names.sort();
    names
}

#[test]
fn same_seed_gives_same_bytes_across_runs_and_jobs() {
    let p = Project::new();
    p.write(
        "p.toml",
        &SMALL.replace(
            "views = 2",
            "views = 3\ndepth_noise_m = 0.002\ndropout = 0.1",
        ),
    );
    let cache_a = p.path("a");
    let cache_b = p.path("b");
    let a = finish(
        p.command(&[
            "run",
            "p.toml",
            "--jobs",
            "1",
            "--json",
            "--cache",
            cache_a.to_str().unwrap(),
        ])
        .output()
        .unwrap(),
    );
    let b = finish(
        p.command(&[
            "run",
            "p.toml",
            "--jobs",
            "2",
            "--json",
            "--cache",
            cache_b.to_str().unwrap(),
        ])
        .output()
        .unwrap(),
    );
    assert_eq!(a.code, 0, "{}", a.stderr);
    let keys = |r: &common::Ran| {
        r.json()["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["key"].clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(keys(&a), keys(&b));
    assert_eq!(artifact_names(&p, "a"), artifact_names(&p, "b"));
    // A different seed changes the noisy scans.
    p.write(
        "q.toml",
        &SMALL
            .replace(
                "views = 2",
                "views = 3\ndepth_noise_m = 0.002\ndropout = 0.1",
            )
            .replace("seed = 3", "seed = 4"),
    );
    finish(
        p.command(&["run", "q.toml", "--cache", cache_a.to_str().unwrap()])
            .output()
            .unwrap(),
    );
    assert!(artifact_names(&p, "a").len() > artifact_names(&p, "b").len());
}

fn artifact_of(p: &Project, stage: &str) -> std::path::PathBuf {
    let show = p.run(&["show", "p.toml", stage]);
    let line = show.stdout.lines().next().unwrap();
    std::path::PathBuf::from(line.split("file ").nth(1).unwrap().trim())
}

#[test]
fn corrupt_and_truncated_artifacts_are_detected_and_recomputed() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);

    // A flipped bit: `verify` names the file; the next run that reads it recomputes it.
    let objects = artifact_of(&p, "objects");
    let mut bytes = std::fs::read(&objects).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&objects, &bytes).unwrap();
    let verify = p.run(&["verify"]);
    assert_ne!(verify.code, 0);
    assert!(
        verify
            .stdout
            .contains(objects.file_name().unwrap().to_str().unwrap()),
        "{}",
        verify.stdout
    );
    edit(&p, "views = 2", "views = 3");
    let rerun = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(rerun.code, 0, "{}", rerun.stderr);
    assert!(rerun.stderr.contains("corrupt"), "{}", rerun.stderr);
    assert_eq!(rerun.state("objects"), "executed");
    assert_eq!(p.run(&["verify"]).code, 0);

    // A truncated file is seen without reading it, by its size.
    let voxels = artifact_of(&p, "voxels");
    let bytes = std::fs::read(&voxels).unwrap();
    std::fs::write(&voxels, &bytes[..bytes.len() / 2]).unwrap();
    let status = p.run(&["status", "p.toml", "--json"]);
    assert_eq!(status.state("voxels"), "stale");
    let rerun = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(rerun.state("voxels"), "executed");
    assert_eq!(
        rerun.state("partials"),
        "cached",
        "identical re-output keeps descendants fresh"
    );
    assert_eq!(p.run(&["verify"]).code, 0);
}

/// Starts a run slow enough that a signal lands while `scans` computes, and returns it
/// once that stage is under way.
fn run_until_scans_start(p: &Project) -> std::process::Child {
    p.write(
        "p.toml",
        &SMALL
            .replace("views = 2", "views = 60")
            .replace("resolution = [48, 48]", "resolution = [256, 256]")
            .replace("per_category = 1", "per_category = 3"),
    );
    let mut child = p
        .command(&["run", "p.toml", "--jobs", "1"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(stderr));
    while let Some(Ok(line)) = lines.next() {
        if line.starts_with("[scans] running") {
            break;
        }
    }
    // Keep draining stderr so the child never blocks on a full pipe.
    std::thread::spawn(move || lines.for_each(drop));
    std::thread::sleep(std::time::Duration::from_millis(150));
    child
}

/// After an interruption the cache verifies, and a rerun computes the interrupted stage
/// again but not the one that had finished.
fn assert_resumes_where_it_stopped(p: &Project) {
    assert_eq!(
        p.run(&["verify"]).code,
        0,
        "cache must be consistent after an interruption"
    );
    let resumed = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(resumed.code, 0, "{}", resumed.stderr);
    assert_eq!(resumed.state("objects"), "cached");
    assert_eq!(
        resumed.state("scans"),
        "executed",
        "the signal landed after scans"
    );
    assert_eq!(p.run(&["verify"]).code, 0);
}

#[test]
fn kill_9_mid_run_leaves_a_consistent_cache_and_resumes() {
    let p = Project::new();
    let mut child = run_until_scans_start(&p);
    child.kill().unwrap();
    child.wait().unwrap();
    assert_resumes_where_it_stopped(&p);
}

#[test]
fn sigterm_stops_a_run_like_ctrl_c() {
    let p = Project::new();
    let mut child = run_until_scans_start(&p);
    let pid = child.id().to_string();
    let sent = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(sent.success());
    let status = child.wait().unwrap();
    // Handled, not killed by the signal: the process exits with an error code of its own.
    assert!(status.code().is_some_and(|c| c != 0), "{status:?}");
    assert_resumes_where_it_stopped(&p);
}

#[test]
fn two_concurrent_runs_on_one_cache_both_succeed() {
    let p = Project::new();
    p.write("p.toml", &SMALL.replace("views = 2", "views = 12"));
    let a = p
        .command(&["run", "p.toml", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let b = p
        .command(&["run", "p.toml", "--json", "--variant", "fine"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let c = p
        .command(&["run", "p.toml", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let results: Vec<_> = [a, b, c]
        .into_iter()
        .map(|child| finish(child.wait_with_output().unwrap()))
        .collect();
    for r in &results {
        assert_eq!(r.code, 0, "{}", r.stderr);
    }
    // The shared stages were computed once between the runs of the base pipeline.
    let executed = |stage: &str| {
        [&results[0], &results[2]]
            .iter()
            .filter(|r| r.state(stage) == "executed")
            .count()
    };
    assert!(executed("scans") <= 1);
    assert_eq!(p.run(&["verify"]).code, 0);
    let again = p.run(&["run", "p.toml", "--json"]);
    again.assert_all("cached");
}

#[test]
fn gc_keeps_what_recorded_runs_use() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["sweep", "p.toml"]).code, 0);
    let dry = p.run(&["gc", "--dry-run"]);
    assert!(
        dry.stdout.contains("would remove 0 artifacts"),
        "{}",
        dry.stdout
    );
    edit(&p, "views = 2", "views = 5");
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    // Only the old base partials are unused: the old scans are still the `fine` variant's.
    let dry = p.run(&["gc", "--dry-run"]);
    assert!(
        dry.stdout
            .contains("would remove a result of stage `partials` (partials)"),
        "{}",
        dry.stdout
    );
    let gc = p.run(&["gc"]);
    assert!(gc.stdout.contains("removed 1 artifacts"), "{}", gc.stdout);
    assert_eq!(p.run(&["verify"]).code, 0);
    let after = p.run(&["run", "p.toml", "--json"]);
    after.assert_all("cached");
    let variant = p.run(&["run", "p.toml", "--variant", "three_views", "--json"]);
    assert!(
        variant.states().iter().all(|(_, s)| s == "cached"),
        "variants' records are roots too"
    );
}

#[test]
fn gc_keep_last_keeps_the_results_of_earlier_runs_of_a_variant() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    edit(&p, "views = 2", "views = 5");
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    // The first run's scans and partials are the previous run's: kept with --keep-last 2.
    let dry = p.run(&["gc", "--dry-run", "--keep-last", "2"]);
    assert!(
        dry.stdout.contains("would remove 0 artifacts"),
        "{}",
        dry.stdout
    );
    // Without it, only the latest run counts, and the dry run names what goes and whose.
    let dry = p.run(&["gc", "--dry-run"]);
    for text in [
        "would remove a result of stage `scans` (scans) of small / base",
        "would remove a result of stage `partials` (partials) of small / base",
        "would remove the records of 1 runs older than the last 1",
    ] {
        assert!(dry.stdout.contains(text), "{text}: {}", dry.stdout);
    }
    assert_eq!(p.run(&["gc", "--keep-last", "2"]).code, 0);
    edit(&p, "views = 5", "views = 2");
    let back = p.run(&["run", "p.toml", "--json"]);
    back.assert_all("cached");
    assert_eq!(p.run(&["verify"]).code, 0);
}

#[test]
fn a_run_of_named_stages_runs_them_and_what_they_need_and_keeps_the_rest() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let first = p.run(&["run", "p.toml", "voxels", "--json"]);
    assert_eq!(first.code, 0, "{}", first.stderr);
    let ran: Vec<String> = first.states().into_iter().map(|(s, _)| s).collect();
    assert_eq!(ran, vec!["objects", "voxels"]);

    let all = p.run(&["run", "p.toml", "--json"]);
    assert_eq!(all.state("voxels"), "cached");
    assert_eq!(all.state("scans"), "executed");
    // Running one stage again records it without forgetting the others: gc keeps them.
    assert_eq!(p.run(&["run", "p.toml", "split"]).code, 0);
    assert_eq!(p.run(&["gc"]).code, 0);
    let again = p.run(&["run", "p.toml", "--json"]);
    again.assert_all("cached");

    let typo = p.run(&["run", "p.toml", "voxel"]);
    assert_ne!(typo.code, 0);
    assert!(
        typo.stderr.contains("did you mean `voxels`?"),
        "{}",
        typo.stderr
    );
}

#[test]
fn force_recomputes_one_stage_and_early_cutoff_keeps_the_rest_and_dry_run_runs_nothing() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    let forced = p.run(&["run", "p.toml", "--force", "scans", "--json"]);
    assert_eq!(forced.code, 0, "{}", forced.stderr);
    assert_eq!(forced.state("scans"), "executed");
    // The same bytes again: what reads the scans stays cached.
    assert_eq!(forced.state("partials"), "cached");
    assert_eq!(forced.state("objects"), "cached");

    edit(&p, "views = 2", "views = 3");
    let dry = p.run(&["run", "p.toml", "--dry-run"]);
    assert_eq!(dry.code, 0, "{}", dry.stderr);
    assert!(
        dry.stdout.contains("would run 2 of 5 stages"),
        "{}",
        dry.stdout
    );
    let status = p.run(&["status", "p.toml", "--json"]);
    assert_eq!(status.state("scans"), "stale", "the dry run ran nothing");
    let bad = p.run(&["run", "p.toml", "--force", "scan"]);
    assert!(
        bad.stderr.contains("did you mean `scans`?"),
        "{}",
        bad.stderr
    );
}

#[test]
fn gc_and_verify_beside_a_running_run_delete_nothing_and_find_nothing_bad() {
    let p = Project::new();
    let child = run_until_scans_start(&p);
    // gc refuses while a run holds the cache; verify reads beside it.
    let gc = p.run(&["gc"]);
    assert_ne!(gc.code, 0, "gc must not run beside a run");
    assert!(gc.stderr.contains("in use"), "{}", gc.stderr);
    let verify = p.run(&["verify"]);
    assert_eq!(verify.code, 0, "{}{}", verify.stdout, verify.stderr);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(p.run(&["verify"]).code, 0);
    p.run(&["run", "p.toml", "--json"]).assert_all("cached");
}

#[test]
fn status_tells_a_stage_that_will_rerun_from_one_that_may_stay_cached() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    edit(&p, "views = 2", "views = 3");
    let status = p.run(&["status", "p.toml", "--json"]);
    let reasons = |stage: &str| -> String {
        let stages = status.json()["stages"].as_array().unwrap().clone();
        let s = stages.iter().find(|s| s["name"] == stage).unwrap().clone();
        s["reasons"].to_string()
    };
    assert!(reasons("scans").contains("param `views` changed from 2 to 3"));
    assert!(!reasons("scans").contains("may stay cached"));
    // The partials read the scans: if they came out the same, nothing below would rerun.
    assert!(
        reasons("partials").contains("may stay cached"),
        "{}",
        reasons("partials")
    );
}

/// The report's lines without the run's wall time, which differs between any two runs.
fn without_wall_time(stdout: &str) -> String {
    (stdout.lines())
        .map(|l| match l.rsplit_once(", ") {
            Some((counts, wall)) if wall.ends_with(" s") && counts.contains("cached") => counts,
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn nothing_executed(stdout: &str) -> bool {
    stdout.lines().any(|l| l.starts_with("0 executed"))
}

#[test]
fn a_no_op_rerun_is_answered_from_its_memo_until_something_it_rests_on_changes() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    // What a memo rests on must have settled, as the file index requires of what it keeps.
    std::thread::sleep(std::time::Duration::from_millis(2200));
    let full = p.run(&["run", "p.toml"]);
    assert_eq!(full.code, 0, "{}", full.stderr);
    let memos = std::fs::read_dir(p.path("cache/noop")).unwrap().count();
    assert_eq!(memos, 1, "the fully cached run left a memo");

    // Answered from the memo, the rerun opens no cache folder (the full path would make
    // `tmp/` again) and prints what the full path printed.
    std::fs::remove_dir(p.path("cache/tmp")).unwrap();
    let replayed = p.run(&["run", "p.toml"]);
    assert_eq!(replayed.code, 0, "{}", replayed.stderr);
    assert!(!p.path("cache/tmp").exists(), "the memo answered");
    assert_eq!(
        without_wall_time(&replayed.stdout),
        without_wall_time(&full.stdout)
    );
    assert_eq!(replayed.stderr, full.stderr);

    // Another command (a setting) is not this one's memo.
    let set = p.run(&["run", "p.toml", "-s", "voxels.size=20"]);
    assert!(!nothing_executed(&set.stdout), "{}", set.stdout);

    // An output gone: its stage computes again.
    let voxels = artifact_of(&p, "voxels");
    std::fs::remove_file(&voxels).unwrap();
    let rerun = p.run(&["run", "p.toml"]);
    assert!(rerun.stdout.contains("1 executed"), "{}", rerun.stdout);

    // The pipeline edited to the same size: the full path plans it again.
    std::thread::sleep(std::time::Duration::from_millis(2200));
    assert_eq!(p.run(&["run", "p.toml"]).code, 0);
    assert!(nothing_executed(&p.run(&["run", "p.toml"]).stdout));
    edit(&p, "seed = 3", "seed = 4");
    let edited = p.run(&["run", "p.toml"]);
    assert!(!nothing_executed(&edited.stdout), "{}", edited.stdout);

    // `gc` removes the memos with what they rest on.
    assert_eq!(p.run(&["gc"]).code, 0);
    assert!(std::fs::read_dir(p.path("cache/noop")).map_or(true, |d| d.count() == 0));
}
