//! Retrieval of one 2048-point query against 500 knowledge-base objects of 2048 points,
//! without and with alignment, exhaustive and with the exact early stop. Writes the clouds
//! to `target/bench-retrieval/` for `bench/retrieval_scipy.py` (scipy's cKDTree on the
//! same clouds).
//!
//! cargo bench -p volgrasp-affordance

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use volgrasp_affordance::{Alignment, household, match_one};
use volgrasp_geometry::Vec3;
use volgrasp_geometry::cloud::{Indexed, sample_surface};

const OBJECTS: usize = 500;
const POINTS: usize = 2048;

fn cloud_of(class: &str, seed: u64) -> Vec<Vec3> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut mesh = volgrasp_geometry::Mesh::default();
    for (_, part) in household::build(class, &mut rng, 24) {
        mesh.append(&part);
    }
    sample_surface(&mesh, POINTS, &mut rng)
}

fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let out = f();
    (out, t.elapsed().as_secs_f64())
}

/// The fastest of `REPEATS` runs: the least disturbed by whatever else the machine does.
fn fastest<T>(mut f: impl FnMut() -> T) -> (T, f64) {
    let (mut out, mut best) = timed(&mut f);
    for _ in 1..REPEATS {
        let (o, s) = timed(&mut f);
        (out, best) = (o, best.min(s));
    }
    (out, best)
}

/// Matches bench/retrieval_scipy.py.
const REPEATS: usize = 3;

fn best(query: &Indexed, kb: &[Indexed], alignment: Alignment, early_stop: bool) -> (usize, f64) {
    let mut best = (usize::MAX, f64::INFINITY);
    for (k, c) in kb.iter().enumerate() {
        let bound = if early_stop { best.1 } else { f64::INFINITY };
        if let Some((_, d)) = match_one(query, c, alignment, 10, bound)
            && d < best.1
        {
            best = (k, d);
        }
    }
    best
}

fn main() {
    // `cargo test --all-targets` runs benches once without `--bench`: skip the timing then.
    if !std::env::args().any(|a| a == "--bench") {
        println!("benchmark skipped (run it with cargo bench)");
        return;
    }
    let classes = household::CLASSES;
    let clouds: Vec<Vec<Vec3>> = (0..OBJECTS)
        .map(|k| cloud_of(classes[k % classes.len()], k as u64))
        .collect();
    let query_points = cloud_of("mug", 10_000);
    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/bench-retrieval");
    std::fs::create_dir_all(&out).unwrap();
    let bytes = |c: &[Vec3]| {
        c.iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>()
    };
    std::fs::write(out.join("query.f64"), bytes(&query_points)).unwrap();
    std::fs::write(
        out.join("kb.f64"),
        clouds.iter().flat_map(|c| bytes(c)).collect::<Vec<u8>>(),
    )
    .unwrap();

    let (kb, index_s) = fastest(|| {
        clouds
            .iter()
            .map(|c| Indexed::new(c.clone()))
            .collect::<Vec<_>>()
    });
    let query = Indexed::new(query_points);
    println!(
        "{OBJECTS} objects x {POINTS} points; indexing (KD-trees): {:.1} ms",
        index_s * 1e3
    );
    let ((full, _), full_s) = fastest(|| best(&query, &kb, Alignment::None, false));
    let ((stop, _), stop_s) = fastest(|| best(&query, &kb, Alignment::None, true));
    assert_eq!(full, stop, "the early stop must find the same best match");
    println!(
        "no alignment, all distances:          {:8.1} ms",
        full_s * 1e3
    );
    println!(
        "no alignment, exact best (early stop): {:8.1} ms",
        stop_s * 1e3
    );
    let ((full_a, _), full_a_s) = fastest(|| best(&query, &kb, Alignment::PcaIcp, false));
    let ((stop_a, _), stop_a_s) = fastest(|| best(&query, &kb, Alignment::PcaIcp, true));
    assert_eq!(full_a, stop_a);
    println!(
        "PCA+ICP alignment, all distances:     {:8.1} ms",
        full_a_s * 1e3
    );
    println!(
        "PCA+ICP alignment, best (early stop): {:8.1} ms",
        stop_a_s * 1e3
    );
    println!(
        "best match: object {full} (class {}), aligned: {full_a} ({})",
        classes[full % classes.len()],
        classes[full_a % classes.len()]
    );
    for alignment in [Alignment::None, Alignment::PcaIcp] {
        let (_, par_s) = fastest(|| {
            use rayon::prelude::*;
            kb.par_iter()
                .map(|c| {
                    match_one(&query, c, alignment, 10, f64::INFINITY)
                        .unwrap()
                        .1
                })
                .collect::<Vec<_>>()
        });
        println!(
            "{alignment:?}, all distances, {} threads: {:8.1} ms",
            rayon::current_num_threads(),
            par_s * 1e3
        );
    }
    indexing();
}

/// Indexing: writing and reading back the built-in knowledge base and sampling its clouds,
/// and parsing the official sample file to estimate the full AffordPose set.
fn indexing() {
    use volgrasp_affordance::affordpose;
    for per_class in [4, 50] {
        let dir = tempfile::tempdir().unwrap();
        let (_, write_s) = timed(|| {
            household::write(dir.path(), per_class, 32, |id| {
                ChaCha8Rng::seed_from_u64(id.len() as u64)
            })
            .unwrap()
        });
        let (dataset, load_s) = timed(|| affordpose::load(dir.path(), true).unwrap());
        let (_, sample_s) = timed(|| {
            for i in &dataset.interactions {
                let mut rng = ChaCha8Rng::seed_from_u64(1);
                Indexed::new(sample_surface(&i.object, POINTS, &mut rng));
            }
        });
        println!(
            "built-in kb, {} objects / {} interactions: write {:.0} ms, load {:.0} ms, sample+index {:.0} ms",
            per_class * household::CLASSES.len(),
            dataset.interactions.len(),
            write_s * 1e3,
            load_s * 1e3,
            sample_s * 1e3
        );
    }
    if let Some(sample) = std::env::var_os("VOLGRASP_AFFORDPOSE_SAMPLE") {
        let (dataset, load_s) =
            timed(|| affordpose::load(std::path::Path::new(&sample), true).unwrap());
        let i = &dataset.interactions[0];
        let (_, sample_s) = timed(|| {
            Indexed::new(sample_surface(
                &i.object,
                POINTS,
                &mut ChaCha8Rng::seed_from_u64(1),
            ))
        });
        println!(
            "official sample ({} object triangles): parse {:.1} ms, sample+index {:.1} ms; full AffordPose (26,712 files, 641 objects) ~ {:.0} s on one core",
            i.object.triangles.len(),
            load_s * 1e3,
            sample_s * 1e3,
            26_712.0 * load_s + 641.0 * sample_s
        );
    }
}
