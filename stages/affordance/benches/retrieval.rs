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

    let (kb, index_s) = timed(|| {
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
    let ((full, _), full_s) = timed(|| best(&query, &kb, Alignment::None, false));
    let ((stop, _), stop_s) = timed(|| best(&query, &kb, Alignment::None, true));
    assert_eq!(full, stop, "the early stop must find the same best match");
    println!(
        "no alignment, all distances:          {:8.1} ms",
        full_s * 1e3
    );
    println!(
        "no alignment, exact best (early stop): {:8.1} ms",
        stop_s * 1e3
    );
    let ((full_a, _), full_a_s) = timed(|| best(&query, &kb, Alignment::PcaIcp, false));
    let ((stop_a, _), stop_a_s) = timed(|| best(&query, &kb, Alignment::PcaIcp, true));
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
}
