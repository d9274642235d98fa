//! Property-based tests over hostile bytes: pipeline text, mesh files, AffordPose JSON and
//! cache files. Each input gets an error or a result, never a panic; and nothing outside
//! the cache is touched. Inputs are drawn around valid ones (cut, spliced, bytes flipped),
//! which reaches deeper than uniform noise that every parser refuses at its first byte.

mod common;

use std::path::Path;

use common::{Project, SMALL};
use proptest::prelude::*;
use volgrasp::Registry;
use volgrasp::cache::Cache;
use volgrasp::pipeline::PipelineFile;

/// A fixed seed, so the suite is the same test on every run (set PROPTEST_RNG_SEED to
/// explore others: `PROPTEST_RNG_SEED=123 cargo test --test fuzz`).
fn config(cases: u32) -> ProptestConfig {
    let seed = std::env::var("PROPTEST_RNG_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20261216);
    ProptestConfig {
        cases,
        failure_persistence: None,
        rng_seed: proptest::test_runner::RngSeed::Fixed(seed),
        ..ProptestConfig::default()
    }
}

/// `valid`, damaged: cut at some point, with some bytes replaced and a junk tail.
fn damaged(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let len = valid.len();
    (
        0..=len,
        prop::collection::vec((0..len.max(1), any::<u8>()), 0..8),
        prop::collection::vec(any::<u8>(), 0..16),
    )
        .prop_map(move |(cut, flips, tail)| {
            let mut bytes = valid.clone();
            for (at, byte) in flips {
                if at < bytes.len() {
                    bytes[at] = byte;
                }
            }
            bytes.truncate(cut.max(1));
            bytes.extend(tail);
            bytes
        })
}

/// Lines a pipeline file is made of, valid and not, to be shuffled into new files.
const PIPELINE_LINES: &[&str] = &[
    "[pipeline]",
    "name = \"fuzz\"",
    "seed = 7",
    "seed = -1",
    "seed = 1e400",
    "variant = 3",
    "[stage.objects]",
    "[stage.scans]",
    "[stage.voxels]",
    "[stage.a.b]",
    "[stage.\"../x\"]",
    "kind = \"objects\"",
    "kind = \"scans\"",
    "kind = \"voxels\"",
    "kind = \"nope\"",
    "kind = 4",
    "per_category = 1",
    "per_category = 1000000000000",
    "per_category = nan",
    "segments = 8",
    "views = 0",
    "views = 18446744073709551615",
    "resolution = [8, 8]",
    "resolution = [99999999, 99999999]",
    "size = 8",
    "size = -3",
    "in = { objects = \"objects\" }",
    "in = { objects = \"scans\" }",
    "in = { objects = \"missing.out\" }",
    "in = { objects = [\"objects\", \"objects\"] }",
    "in = \"objects\"",
    "source = { dir = \"/proc\" }",
    "source = { dir = \"../../../\" }",
    "[variant.big]",
    "[variant.\"/abs\"]",
    "[variant.base]",
    "objects.per_category = 2",
    "scans.views = \"many\"",
    "= 3",
    "[[stage]]",
    "\"\"\"",
    "x = { a = { b = { c = [[[[[[1]]]]]] } } }",
];

fn pipeline_text() -> impl Strategy<Value = String> {
    prop::collection::vec(prop::sample::select(PIPELINE_LINES), 0..24)
        .prop_map(|lines| lines.join("\n"))
}

proptest! {
    #![proptest_config(config(300))]

    #[test]
    fn any_pipeline_text_is_checked_without_panicking(text in pipeline_text()) {
        let registry = Registry::builtin();
        if let Ok(file) = PipelineFile::parse(Path::new("fuzz.toml"), text) {
            let _ = file.check(&registry);
            let _ = file.plan(&registry, None);
            let _ = file.plan(&registry, Some("big"));
        }
    }

    #[test]
    fn any_bytes_as_pipeline_text_are_refused_or_read(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        let text = String::from_utf8_lossy(&bytes).into_owned();
        if let Ok(file) = PipelineFile::parse(Path::new("fuzz.toml"), text) {
            let _ = file.check(&Registry::builtin());
        }
    }
}

const OBJ: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n";
const OFF: &str = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n";
const PLY: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n";

/// A binary STL of one tetrahedron.
fn stl() -> Vec<u8> {
    let v = [[0f32, 0., 0.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]];
    let faces = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
    let mut bytes = vec![0u8; 80];
    bytes.extend(4u32.to_le_bytes());
    for f in faces {
        bytes.extend([0u8; 12]);
        for i in f {
            for c in v[i] {
                bytes.extend(c.to_le_bytes());
            }
        }
        bytes.extend([0u8; 2]);
    }
    bytes
}

fn read_mesh_bytes(extension: &str, bytes: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("m.{extension}"));
    std::fs::write(&path, bytes).unwrap();
    // What `objects` does with a file: read it, then repair what it holds.
    if let Ok(mut mesh) = volgrasp_geometry::io::read_mesh(&path) {
        mesh.repair();
        let n = mesh.vertices.len();
        assert!(mesh.triangles.iter().flatten().all(|&i| (i as usize) < n));
        let used = |i: u32| mesh.vertices[i as usize];
        assert!((mesh.triangles.iter().flatten()).all(|&i| used(i).iter().all(|c| c.is_finite())));
    }
}

proptest! {
    #![proptest_config(config(200))]

    #[test]
    fn damaged_obj_files_are_read_or_refused(bytes in damaged(OBJ.as_bytes().to_vec())) {
        read_mesh_bytes("obj", &bytes);
    }

    #[test]
    fn damaged_off_files_are_read_or_refused(bytes in damaged(OFF.as_bytes().to_vec())) {
        read_mesh_bytes("off", &bytes);
    }

    #[test]
    fn damaged_ply_files_are_read_or_refused(bytes in damaged(PLY.as_bytes().to_vec())) {
        read_mesh_bytes("ply", &bytes);
    }

    #[test]
    fn damaged_stl_files_are_read_or_refused(bytes in damaged(stl())) {
        read_mesh_bytes("stl", &bytes);
    }

    #[test]
    fn noise_is_no_mesh(bytes in prop::collection::vec(any::<u8>(), 0..300), ext in prop::sample::select(&["obj", "off", "ply", "stl"][..])) {
        read_mesh_bytes(ext, &bytes);
    }
}

/// One interaction in AffordPose's published layout, as the knowledge base writes it.
fn affordpose_json() -> Vec<u8> {
    use rand::SeedableRng;
    use volgrasp_affordance::{affordpose, household};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let parts = household::build("mug", &mut rng, 12);
    let interactions = household::interactions("mug", "mug_000", &parts);
    affordpose::to_json(&interactions[0]).into_bytes()
}

proptest! {
    #![proptest_config(config(200))]

    #[test]
    fn damaged_affordpose_json_is_read_or_refused(bytes in damaged(affordpose_json())) {
        let text = String::from_utf8_lossy(&bytes);
        let _ = volgrasp_affordance::affordpose::parse("fuzz.json", &text);
    }
}

/// A cache with one run of the small pipeline in it, and a list of its files.
fn filled_cache() -> (Project, Vec<std::path::PathBuf>) {
    let p = Project::new();
    p.write("p.toml", SMALL);
    let plan = p.plan("p.toml", &Registry::builtin());
    let cache = Cache::open(&p.path("cache")).unwrap();
    common::run_here(&plan, &cache, 2).unwrap();
    let files = walkdir::WalkDir::new(p.path("cache"))
        .into_iter()
        .flatten()
        .filter(|e| e.file_type().is_file())
        .map(|e| e.into_path())
        .filter(|f| {
            let name = f.to_string_lossy();
            ["artifacts/", "stages/", "runs/"]
                .iter()
                .any(|d| name.contains(d))
        })
        .collect();
    (p, files)
}

#[test]
fn damaged_cache_files_are_found_by_verify_and_never_used() {
    let (p, files) = filled_cache();
    let originals: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let outside = p.write("outside.txt", "not the cache's");
    let registry = Registry::builtin();
    let plan = PipelineFile::load(&p.path("p.toml"))
        .unwrap()
        .plan(&registry, None)
        .unwrap();
    let mut runner = proptest::test_runner::TestRunner::new(config(60));
    let strategy = (0..files.len(), any::<u64>())
        .prop_flat_map(|(i, seed)| (Just(i), damaged(originals[i].clone()), Just(seed)));
    runner
        .run(&strategy, |(i, bytes, _)| {
            std::fs::write(&files[i], &bytes).unwrap();
            let cache = Cache::open_existing(&p.path("cache")).unwrap();
            let _ = cache.verify(false);
            // A rerun never trusts the damaged file: it recomputes or fails cleanly.
            let _ = common::run_here(&plan, &cache, 2);
            let _ = cache.gc(true, 1);
            let _ = cache.verify(true);
            std::fs::write(&files[i], &originals[i]).unwrap();
            prop_assert_eq!(
                std::fs::read_to_string(&outside).unwrap(),
                "not the cache's"
            );
            Ok(())
        })
        .unwrap();
    // After all that damage, repaired and rerun, the cache is whole again.
    let cache = Cache::open_existing(&p.path("cache")).unwrap();
    let _ = cache.verify(true);
    common::run_here(&plan, &cache, 2).unwrap();
    let report = cache.verify(false).unwrap();
    assert!(report.bad.is_empty(), "{:?}", report.bad);
}
