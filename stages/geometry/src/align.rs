//! Rigid alignment of two clouds whose poses differ: principal-axis frames with the four
//! proper sign hypotheses, each refined by point-to-point ICP, keeping the one with the
//! smallest Chamfer distance.
//!
//! Why this: the knowledge base's objects and a reconstruction have arbitrary relative
//! poses, and a global search over rotations is costly. Principal axes fix a rotation up to
//! the signs of the axes (four proper rotations once the determinant is +1); ICP then
//! removes what the axes get wrong on near-symmetric shapes. Scale is kept (metric
//! retrieval): volume is part of what is being matched.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::Vec3;
use crate::cloud::{Indexed, chamfer_bounded};

fn centroid(points: &[Vec3]) -> Vector3<f64> {
    points
        .iter()
        .fold(Vector3::zeros(), |s, p| s + Vector3::new(p[0], p[1], p[2]))
        / points.len().max(1) as f64
}

/// The principal axes as the columns of a proper rotation, largest variance first.
fn principal_axes(points: &[Vec3], c: &Vector3<f64>) -> Matrix3<f64> {
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::new(p[0], p[1], p[2]) - c;
        cov += d * d.transpose();
    }
    let eigen = cov.symmetric_eigen();
    let mut order = [0, 1, 2];
    order.sort_by(|&i, &j| eigen.eigenvalues[j].total_cmp(&eigen.eigenvalues[i]));
    let mut axes = Matrix3::from_columns(&order.map(|i| eigen.eigenvectors.column(i).into_owned()));
    if axes.determinant() < 0.0 {
        axes.set_column(2, &(-axes.column(2)));
    }
    axes
}

/// The rigid transform minimizing Σ |R·from + t − to|² (Kabsch).
fn kabsch(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Isometry3<f64> {
    let n = from.len().max(1) as f64;
    let (cf, ct) = (
        from.iter().sum::<Vector3<f64>>() / n,
        to.iter().sum::<Vector3<f64>>() / n,
    );
    let h: Matrix3<f64> = from
        .iter()
        .zip(to)
        .map(|(f, t)| (f - cf) * (t - ct).transpose())
        .sum();
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let d = (v_t.transpose() * u.transpose()).determinant().signum();
    let r = v_t.transpose() * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::from(ct - rotation * cf), rotation)
}

/// Refines `b_to_a` by `iterations` of point-to-point ICP (each of the points `b` to its
/// nearest point of `a`). `b` is best in a spatially coherent order (see
/// [`Indexed::ordered`]).
pub fn icp(
    a: &Indexed,
    b: &[Vec3],
    mut b_to_a: Isometry3<f64>,
    iterations: usize,
) -> Isometry3<f64> {
    let from: Vec<Vector3<f64>> = b.iter().map(|p| Vector3::new(p[0], p[1], p[2])).collect();
    let mut moved = vec![[0.0; 3]; b.len()];
    let mut nearest = vec![(0, 0.0); b.len()];
    for _ in 0..iterations {
        for (m, p) in moved.iter_mut().zip(&from) {
            let q = b_to_a * Point3::from(*p);
            *m = [q.x, q.y, q.z];
        }
        a.nearest_each(&moved, &mut nearest);
        let to: Vec<Vector3<f64>> = nearest
            .iter()
            .map(|&(i, _)| Vector3::from(a.points[i]))
            .collect();
        b_to_a = kabsch(&from, &to);
    }
    b_to_a
}

/// The transform carrying `b` onto `a`, and the Chamfer distance after it. Hypotheses that
/// cannot beat `bound` are dropped early; `None` when none can. ICP runs on a quarter of
/// `b`, the first 8 of every 32 points in tree order: patches spread over the surface (the
/// pose is settled long before the cloud is exhausted), each compact enough for one block
/// of nearest-neighbour queries. The Chamfer distance that ranks the hypotheses uses every
/// point.
pub fn align(
    a: &Indexed,
    b: &Indexed,
    icp_iterations: usize,
    bound: f64,
) -> Option<(Isometry3<f64>, f64)> {
    let (ca, cb) = (centroid(&a.points), centroid(&b.points));
    let sparse: Vec<Vec3> = b
        .ordered()
        .chunks(32)
        .flat_map(|c| c.iter().take(8))
        .copied()
        .collect();
    let (ea, eb) = (
        principal_axes(&a.points, &ca),
        principal_axes(&b.points, &cb),
    );
    let mut best: Option<(Isometry3<f64>, f64)> = None;
    for signs in [
        [1.0, 1.0, 1.0],
        [1.0, -1.0, -1.0],
        [-1.0, 1.0, -1.0],
        [-1.0, -1.0, 1.0],
    ] {
        let r = ea * Matrix3::from_diagonal(&Vector3::from(signs)) * eb.transpose();
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let start = Isometry3::from_parts(Translation3::from(ca - rotation * cb), rotation);
        let refined = icp(a, &sparse, start, icp_iterations);
        let limit = best.map_or(bound, |(_, d)| d.min(bound));
        if let Some(d) = chamfer_bounded(a, b, &refined, limit) {
            best = Some((refined, d));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::sample_surface;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn kabsch_recovers_an_exact_transform() {
        let t = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, 1.1, -0.4));
        let from: Vec<Vector3<f64>> = (0..20)
            .map(|i| Vector3::new((i as f64).sin(), (i as f64 * 0.7).cos(), i as f64 * 0.05))
            .collect();
        let to: Vec<_> = from.iter().map(|p| (t * Point3::from(*p)).coords).collect();
        let found = kabsch(&from, &to);
        assert!((found.to_homogeneous() - t.to_homogeneous()).norm() < 1e-9);
    }

    #[test]
    fn recovers_a_random_pose_of_an_asymmetric_object() {
        // An L-shaped bracket: no symmetry, so the pose is unique.
        let mut mesh = crate::shapes::cuboid([0.0, 0.0, 0.0], [0.12, 0.03, 0.02]);
        mesh.append(&crate::shapes::cuboid([0.0, 0.0, 0.0], [0.03, 0.08, 0.02]));
        mesh.append(&crate::shapes::cuboid([0.0, 0.0, 0.0], [0.02, 0.02, 0.06]));
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let original = sample_surface(&mesh, 1500, &mut rng);
        for seed in 0..4u64 {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            use rand::RngExt;
            let axis = Vector3::new(
                r.random_range(-1.0..1.0),
                r.random_range(-1.0..1.0),
                r.random_range(-1.0..1.0),
            ) * 3.0;
            let truth = Isometry3::new(Vector3::new(0.2, -0.1, 0.05), axis);
            let moved: Vec<Vec3> = sample_surface(&mesh, 1500, &mut rng)
                .iter()
                .map(|p| {
                    let q = truth * Point3::new(p[0], p[1], p[2]);
                    [q.x, q.y, q.z]
                })
                .collect();
            let (a, b) = (Indexed::new(moved), Indexed::new(original.clone()));
            let (found, _) = align(&a, &b, 20, f64::INFINITY).unwrap();
            let angle = (found.rotation.inverse() * truth.rotation)
                .angle()
                .to_degrees();
            let offset = (found.translation.vector - truth.translation.vector).norm();
            assert!(
                angle < 2.0 && offset < 0.003,
                "seed {seed}: {angle:.2}° and {offset:.4} m off"
            );
        }
    }
}
