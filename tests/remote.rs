//! The shared remote cache, end to end: two caches (two machines) sharing one remote, on a
//! folder here and on a real S3-compatible server in the ignored test that CI runs.

mod common;

use std::path::Path;

use common::{Project, Ran, SMALL};
use volgrasp::Registry;
use volgrasp::cache::{Cache, CacheError};
use volgrasp::remote::Remote;
use volgrasp::store::{Listed, Store};

fn files_under(dir: &Path) -> Vec<std::path::PathBuf> {
    walkdir::WalkDir::new(dir)
        .into_iter()
        .filter_map(Result::ok)
        .filter(|e| e.file_type().is_file())
        .map(|e| e.into_path())
        .collect()
}

fn run(p: &Project, cache: &str, remote: &str, args: &[&str]) -> Ran {
    let mut all = vec!["--cache", cache, "--remote", remote];
    all.extend_from_slice(args);
    p.run(&all)
}

/// What the two-machine tests check, on any remote: the second cache computes nothing and
/// downloads only what it reads; a corrupt remote object is recomputed, never used.
/// `overwrite(name, bytes)` replaces an object on the remote behind volgrasp's back.
fn two_machines_share_one_remote(p: &Project, remote: &str, overwrite: impl Fn(&str, &[u8])) {
    p.write("p.toml", SMALL);
    let first = run(p, "a", remote, &["run", "p.toml", "--json"]);
    assert_eq!(first.code, 0, "{}", first.stderr);
    first.assert_all("executed");

    // A second machine: every stage is on the remote, none runs, nothing is downloaded.
    let status = run(p, "b", remote, &["status", "p.toml", "--json"]);
    status.assert_all("remote");
    let second = run(p, "b", remote, &["run", "p.toml", "--json"]);
    assert_eq!(second.code, 0, "{}", second.stderr);
    second.assert_all("remote");
    assert!(files_under(&p.path("b/artifacts")).is_empty());
    let rerun = run(p, "b", remote, &["run", "p.toml", "--json"]);
    rerun.assert_all("cached");
    // Reading a result downloads that result alone, checked.
    let show = run(p, "b", remote, &["show", "p.toml", "voxels"]);
    assert_eq!(show.code, 0, "{}", show.stderr);
    assert_eq!(files_under(&p.path("b/artifacts")).len(), 1);
    assert_eq!(p.run(&["--cache", "b", "verify"]).code, 0);

    // A third machine whose remote copy of the scans is truncated: the lookup sees it, and
    // the scans are computed again, uploaded whole, and used.
    let scans = first.key("scans");
    let manifest = p.path(&format!("a/stages/{}/{scans}.json", &scans[..2]));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(manifest).unwrap()).unwrap();
    let hash = manifest["outputs"]["views"]["hash"]
        .as_str()
        .unwrap()
        .to_string();
    overwrite(
        &format!("artifacts/{}/{hash}.arrow", &hash[..2]),
        b"truncated",
    );
    p.write(
        "carve.toml",
        &format!(
            "{SMALL}\n[stage.carving]\nkind = \"space_carving\"\n\
             in = {{ scans = \"scans\", voxels = \"voxels\", split = \"split\" }}\nviews = [1]\n"
        ),
    );
    let edited = run(p, "c", remote, &["run", "carve.toml", "--json"]);
    assert_eq!(edited.code, 0, "{}", edited.stderr);
    assert!(edited.stderr.contains("corrupt"), "{}", edited.stderr);
    assert_eq!(edited.state("scans"), "executed");
    assert_eq!(edited.state("carving"), "executed");
    assert_eq!(edited.state("voxels"), "remote");
    assert_eq!(p.run(&["--cache", "c", "verify"]).code, 0);
    // The remote has a whole copy again: a fourth machine reads it.
    let fourth = run(p, "d", remote, &["show", "p.toml", "scans"]);
    assert_eq!(fourth.code, 0, "{}", fourth.stderr);

    // A copy of the right size with other bytes is caught when read, and recomputed.
    let voxels = p.run(&["--cache", "a", "path", "p.toml", "voxels"]);
    let voxels = p.path(voxels.stdout.trim());
    let file = voxels.file_name().unwrap().to_str().unwrap();
    let name = format!("artifacts/{}/{file}", &file[..2]);
    let mut flipped = std::fs::read(&voxels).unwrap();
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0xff;
    overwrite(&name, &flipped);
    let show = run(p, "e", remote, &["show", "p.toml", "voxels"]);
    assert_ne!(show.code, 0);
    assert!(show.stderr.contains("corrupt"), "{}", show.stderr);
    let rerun = run(p, "e", remote, &["run", "p.toml", "--json"]);
    assert_eq!(rerun.state("voxels"), "executed");
    assert_eq!(run(p, "f", remote, &["show", "p.toml", "voxels"]).code, 0);
}

/// Two machines computing the same new pipeline at once on one remote: both succeed (the
/// uploads are create-if-absent) and a third takes every stage from the remote.
fn concurrent_runs_share_one_remote(p: &Project, remote: &str) {
    p.write("q.toml", &SMALL.replace("seed = 3", "seed = 4"));
    let spawn = |cache: &str| {
        p.command(&["--cache", cache, "--remote", remote, "run", "q.toml"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (x, y) = (spawn("x"), spawn("y"));
    for child in [x, y] {
        let ran = common::finish(child.wait_with_output().unwrap());
        assert_eq!(ran.code, 0, "{}", ran.stderr);
    }
    run(p, "z", remote, &["run", "q.toml", "--json"]).assert_all("remote");
    for cache in ["x", "y", "z"] {
        assert_eq!(p.run(&["--cache", cache, "verify"]).code, 0);
    }
}

#[test]
fn two_caches_share_a_folder_remote() {
    let p = Project::new();
    let remote = p.path("shared");
    let remote = remote.to_str().unwrap();
    two_machines_share_one_remote(&p, remote, |name, bytes| {
        std::fs::write(Path::new(remote).join(name), bytes).unwrap();
    });
    concurrent_runs_share_one_remote(&p, remote);
}

#[test]
fn push_pull_and_the_remote_gc() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let remote = p.path("shared");
    let remote = remote.to_str().unwrap();
    // Computed without the remote, then pushed.
    assert_eq!(p.run(&["--cache", "a", "run", "p.toml"]).code, 0);
    let push = run(&p, "a", remote, &["push", "p.toml"]);
    assert_eq!(push.code, 0, "{}", push.stderr);
    assert!(push.stdout.contains("pushed 5 stages"), "{}", push.stdout);
    let pull = run(&p, "b", remote, &["pull", "p.toml"]);
    assert_eq!(pull.code, 0, "{}", pull.stderr);
    assert!(pull.stdout.contains("pulled 5 stages"), "{}", pull.stdout);
    p.run(&["--cache", "b", "run", "p.toml", "--json"])
        .assert_all("cached");

    // Every object is named by the run record: nothing to sweep. An orphan younger than
    // the grace period stays; with no grace it goes.
    let orphan = format!("stages/00/{}.json", "0".repeat(64));
    std::fs::create_dir_all(Path::new(remote).join("stages/00")).unwrap();
    std::fs::write(Path::new(remote).join(&orphan), "{}").unwrap();
    let kept = run(&p, "a", remote, &["gc", "--remote-grace-hours", "1"]);
    assert_eq!(kept.code, 0, "{}", kept.stderr);
    assert!(kept.stdout.contains("removed 0 objects"), "{}", kept.stdout);
    assert!(Path::new(remote).join(&orphan).exists());
    let swept = run(&p, "a", remote, &["gc", "--remote-grace-hours", "0"]);
    assert!(
        swept.stdout.contains("removed 1 objects"),
        "{}",
        swept.stdout
    );
    assert!(!Path::new(remote).join(&orphan).exists());
    run(&p, "c", remote, &["run", "p.toml", "--json"]).assert_all("remote");

    let none = p.run(&["--cache", "a", "push", "p.toml"]);
    assert_ne!(none.code, 0);
    assert!(none.stderr.contains("--remote"), "{}", none.stderr);
}

#[test]
fn an_unreachable_remote_fails_clearly_and_loses_nothing() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    // Nothing listens on port 9 of the loopback.
    let r = Project::command(
        &p,
        &["--cache", "a", "--remote", "s3://bucket/x", "run", "p.toml"],
    )
    .env("AWS_ENDPOINT", "http://127.0.0.1:9")
    .env("AWS_ALLOW_HTTP", "true")
    .env("AWS_ACCESS_KEY_ID", "k")
    .env("AWS_SECRET_ACCESS_KEY", "s")
    .env("AWS_REGION", "us-east-1")
    .output()
    .unwrap();
    let r = common::finish(r);
    assert_ne!(r.code, 0);
    assert!(
        r.stderr.contains("remote cache s3://bucket/x"),
        "{}",
        r.stderr
    );
    assert!(r.stderr.contains("local cache is intact"), "{}", r.stderr);
    assert_eq!(p.run(&["--cache", "a", "verify"]).code, 0);
    // Without the remote the same cache runs.
    assert_eq!(p.run(&["--cache", "a", "run", "p.toml"]).code, 0);
}

/// A remote that answers lookups but refuses every upload: a server that went away, or a
/// run killed, between computing a stage and uploading it.
struct RefusesUploads(Remote);

impl Store for RefusesUploads {
    fn location(&self) -> &str {
        self.0.location()
    }
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, CacheError> {
        self.0.get(name)
    }
    fn size(&self, name: &str) -> Result<Option<u64>, CacheError> {
        self.0.size(name)
    }
    fn put_if_absent(&self, _: &str, _: &[u8]) -> Result<bool, CacheError> {
        Err(CacheError::Remote("the upload was refused".into()))
    }
    fn put(&self, _: &str, _: &[u8]) -> Result<(), CacheError> {
        Err(CacheError::Remote("the upload was refused".into()))
    }
    fn delete(&self, name: &str) -> Result<(), CacheError> {
        self.0.delete(name)
    }
    fn list(&self, dir: &str) -> Result<Vec<Listed>, CacheError> {
        self.0.list(dir)
    }
}

#[test]
fn a_result_computed_but_not_uploaded_is_uploaded_by_the_next_run() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let plan = p.plan("p.toml", &Registry::builtin());
    let remote_dir = p.path("remote");
    let remote = || Remote::open(remote_dir.to_str().unwrap()).unwrap();
    let run = |cache: &Cache| common::run_here(&plan, cache, 2);
    let refused = run(&Cache::open(&p.path("a"))
        .unwrap()
        .with_remote(RefusesUploads(remote())));
    let message = refused.unwrap_err().to_string();
    assert!(message.contains("computed, but not uploaded"), "{message}");
    assert!(remote().list("stages").unwrap().is_empty());
    let remote_url = remote_dir.to_str().unwrap();
    let status = self::run(&p, "a", remote_url, &["status", "p.toml"]);
    assert!(
        status.stdout.contains("not uploaded yet"),
        "{}",
        status.stdout
    );

    // The next run finds the result here, and uploads it before anything else.
    let cache = Cache::open(&p.path("a")).unwrap().with_remote(remote());
    let report = run(&cache).unwrap();
    let uploaded = remote().list("stages").unwrap().len();
    let computed = report.stages.iter().filter(|s| s.key.is_some()).count();
    assert_eq!(uploaded, computed, "every computed stage is on the remote");
    assert!(files_under(&p.path("a/pending")).is_empty());
    // A second machine finds them all there.
    let second = self::run(&p, "b", remote_url, &["run", "p.toml", "--json"]);
    assert_eq!(second.code, 0, "{}", second.stderr);
    second.assert_all("remote");
}

/// moto's S3 server on a loopback port, with the bucket `volgrasp-test`.
struct Moto {
    program: String,
    port: u16,
    child: std::process::Child,
}

impl Moto {
    fn start(program: &str, port: u16) -> Moto {
        let child = std::process::Command::new(program)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {program}: {e}"));
        let up = (0..100).any(|_| {
            std::thread::sleep(std::time::Duration::from_millis(100));
            std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
        });
        let moto = Moto {
            program: program.to_string(),
            port,
            child,
        };
        assert!(up, "moto did not start on {}", moto.endpoint());
        moto.python(&format!(
            "boto3.client('s3', endpoint_url='{}').create_bucket(Bucket='volgrasp-test')",
            moto.endpoint()
        ));
        moto
    }

    fn endpoint(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Runs `code` after `import boto3` in moto's environment (boto3 is its dependency),
    /// whose requests are signed as volgrasp's are.
    fn python(&self, code: &str) {
        let python = Path::new(&self.program).with_file_name("python");
        let status = std::process::Command::new(&python)
            .args(["-c", &format!("import boto3; {code}")])
            .status()
            .unwrap_or_else(|e| panic!("running {}: {e}", python.display()));
        assert!(status.success(), "{code}");
    }

    fn stop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Moto {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The same on a real S3-compatible server (moto's server mode, started here), and the
/// server going away between two runs. CI installs moto with `.ci/install-s3` and runs
/// `cargo test --test remote -- --ignored`; `VOLGRASP_TEST_MOTO` names `moto_server`.
#[test]
#[ignore = "needs moto's S3 server: set VOLGRASP_TEST_MOTO to its moto_server (see .ci/install-s3)"]
fn two_caches_share_an_s3_bucket() {
    let program = std::env::var("VOLGRASP_TEST_MOTO").expect("VOLGRASP_TEST_MOTO");
    let port = {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.local_addr().unwrap().port()
    };
    let endpoint = format!("http://127.0.0.1:{port}");
    for (k, v) in [
        ("AWS_ENDPOINT", endpoint.as_str()),
        ("AWS_ALLOW_HTTP", "true"),
        ("AWS_ACCESS_KEY_ID", "test"),
        ("AWS_SECRET_ACCESS_KEY", "test"),
        ("AWS_REGION", "us-east-1"),
    ] {
        // SAFETY: set before this test starts a thread; the binary under test inherits it.
        unsafe { std::env::set_var(k, v) };
    }
    let mut moto = Moto::start(&program, port);
    let p = Project::new();
    let remote = "s3://volgrasp-test/cache";
    two_machines_share_one_remote(&p, remote, |name, bytes| {
        let file = p.write("overwrite.bin", "");
        std::fs::write(&file, bytes).unwrap();
        moto.python(&format!(
            "boto3.client('s3', endpoint_url='{endpoint}').upload_file('{}', 'volgrasp-test', 'cache/{name}')",
            file.display()
        ));
    });
    concurrent_runs_share_one_remote(&p, remote);

    // The server goes away: a stage that must look it up fails, naming it, and the local
    // cache stays whole; once a server answers again (an empty one: moto keeps nothing),
    // the rerun goes on from the local results and uploads the new one.
    moto.stop();
    p.write(
        "more.toml",
        &format!("{SMALL}\n[stage.more]\nkind = \"split\"\nin = {{ objects = \"objects\" }}\ntest_fraction = 0.5\n"),
    );
    let down = run(&p, "a", remote, &["run", "more.toml"]);
    assert_ne!(down.code, 0);
    assert!(
        down.stderr
            .contains("remote cache s3://volgrasp-test/cache"),
        "{}",
        down.stderr
    );
    assert!(
        down.stderr.contains("local cache is intact"),
        "{}",
        down.stderr
    );
    assert_eq!(p.run(&["--cache", "a", "verify"]).code, 0);
    let _moto = Moto::start(&program, port);
    let back = run(&p, "a", remote, &["run", "more.toml", "--json"]);
    assert_eq!(back.code, 0, "{}", back.stderr);
    assert_eq!(back.state("more"), "executed");
    assert_eq!(back.state("scans"), "cached");
    // The new server has only what was computed since: `push` gives it the rest.
    assert_eq!(run(&p, "a", remote, &["push", "more.toml"]).code, 0);
    run(&p, "g", remote, &["status", "more.toml", "--json"]).assert_all("remote");
}

#[test]
fn a_report_written_into_a_new_cache_leaves_a_cache_there() {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let remote = p.path("shared");
    let remote = remote.to_str().unwrap();
    assert_eq!(run(&p, "a", remote, &["run", "p.toml"]).code, 0);
    let report = run(&p, "b", remote, &["report", "p.toml"]);
    assert_eq!(report.code, 0, "{}", report.stderr);
    assert_eq!(p.run(&["--cache", "b", "verify"]).code, 0);
    run(&p, "b", remote, &["run", "p.toml", "--json"]).assert_all("remote");
}
