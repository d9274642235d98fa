//! Depth synthesis and solid voxelization on a ~50k-triangle mesh filling a 512×512 frame,
//! single core. Writes the mesh and camera to `target/bench-geometry/` so that
//! `bench/geometry_open3d.py` measures Open3D on exactly the same input.
//!
//! cargo bench -p volgrasp-geometry

use std::time::Instant;

use volgrasp_geometry::camera::{arc_pose, pose_matrix};
use volgrasp_geometry::io::write_ply;
use volgrasp_geometry::shapes::torus;
use volgrasp_geometry::{Camera, GridSpec, raster, voxelize};

fn median_ms(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[runs / 2]
}

fn main() {
    // `cargo test --all-targets` runs benches once without `--bench`: skip the timing then.
    if !std::env::args().any(|a| a == "--bench") {
        println!("benchmark skipped (run it with cargo bench)");
        return;
    }
    // 2 × 250 × 100 = 50,000 triangles; 0.32 m across, the frame at 1.6 m with 12° is 0.34 m.
    let mesh = torus(0.12, 0.04, 250, 100);
    let camera = Camera::from_fov(512, 512, 12.0);
    let pose = arc_pose(1.6, 60.0, 30.0);
    let spec = GridSpec::centred(64, 0.34);

    let out = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/bench-geometry");
    std::fs::create_dir_all(&out).unwrap();
    write_ply(
        &mesh,
        &mut std::io::BufWriter::new(std::fs::File::create(out.join("mesh.ply")).unwrap()),
    )
    .unwrap();
    let depth = raster::depth_image(&mesh, &camera, &pose, 0.05);
    let grid = voxelize::solid(&mesh, &spec);
    let setup = serde_like_json(&camera, &pose_matrix(&pose), &spec);
    std::fs::write(out.join("setup.json"), setup).unwrap();
    std::fs::write(
        out.join("depth.f32"),
        depth
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
    std::fs::write(out.join("grid.bits"), grid.to_bytes()).unwrap();

    let hits = depth.iter().filter(|d| **d > 0.0).count();
    let depth_ms = median_ms(21, || {
        std::hint::black_box(raster::depth_image(&mesh, &camera, &pose, 0.05));
    });
    let voxel_ms = median_ms(21, || {
        std::hint::black_box(voxelize::solid(&mesh, &spec));
    });
    println!(
        "mesh: {} triangles; {hits} of {} pixels hit",
        mesh.triangles.len(),
        depth.len()
    );
    println!("depth image 512x512 (z-buffer):      {depth_ms:7.2} ms");
    println!(
        "solid voxelization 64^3 (winding):   {voxel_ms:7.2} ms  ({} voxels occupied)",
        grid.count()
    );
    println!("inputs for bench/geometry_open3d.py: {}", out.display());
    volume_convergence();
}

/// Relative error of the voxel volume against the analytic volume, in a 1 m box.
fn volume_convergence() {
    use std::f64::consts::PI;
    use volgrasp_geometry::shapes::{cuboid, cylinder, placed};
    let mut union = cuboid([-0.3, -0.2, -0.15], [0.1, 0.2, 0.15]);
    union.append(&placed(union.clone(), [0.2, 0.05, 0.0]));
    // Overlap of the two boxes: 0.2 × 0.35 × 0.3.
    let union_volume = 2.0 * 0.4 * 0.4 * 0.3 - 0.2 * 0.35 * 0.3;
    let shapes = [
        (
            "box 0.37x0.29x0.23",
            cuboid([-0.181, -0.143, -0.117], [0.189, 0.147, 0.113]),
            0.37 * 0.29 * 0.23,
        ),
        (
            "cylinder r0.3 h0.6",
            cylinder(0.3, -0.3, 0.3, 512),
            PI * 0.09 * 0.6,
        ),
        (
            "torus R0.3 r0.1",
            torus(0.3, 0.1, 512, 256),
            2.0 * PI * PI * 0.3 * 0.01,
        ),
        ("union of 2 boxes", union, union_volume),
    ];
    println!(
        "\nsolid volume, relative error vs analytic (polygonal solids: exact volume is within 0.01% of it):"
    );
    println!(
        "  {:20} {:>9} {:>9} {:>9}",
        "shape", "32^3", "64^3", "128^3"
    );
    for (name, mesh, exact) in shapes {
        let errors: Vec<String> = [32, 64, 128]
            .iter()
            .map(|&m| {
                let spec = GridSpec::centred(m, 1.0);
                let v = voxelize::solid(&mesh, &spec).count() as f64 * spec.voxel.powi(3);
                format!("{:+.2}%", 100.0 * (v / exact - 1.0))
            })
            .collect();
        println!(
            "  {name:20} {:>9} {:>9} {:>9}",
            errors[0], errors[1], errors[2]
        );
    }
}

fn serde_like_json(c: &Camera, pose: &[f64; 16], spec: &GridSpec) -> String {
    format!(
        "{{\"width\":{},\"height\":{},\"fx\":{},\"fy\":{},\"cx\":{},\"cy\":{},\"pose\":{:?},\"grid_size\":{},\"origin\":{:?},\"voxel\":{}}}",
        c.width, c.height, c.fx, c.fy, c.cx, c.cy, pose, spec.size, spec.origin, spec.voxel
    )
}
