//! Triangle meshes in metres, and the repairs real files need.

use std::collections::{HashMap, HashSet};

pub type Vec3 = [f64; 3];

/// An indexed triangle mesh. A solid is a closed surface with outward-facing triangles
/// (counter-clockwise seen from outside); a union of such solids may overlap, since
/// solid voxelization uses the nonzero winding rule.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
}

/// What [`Mesh::repair`] found and changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RepairReport {
    /// Vertices with a NaN or infinite coordinate; triangles using them were dropped.
    pub nonfinite_vertices: usize,
    /// Triangles with a repeated or out-of-range index, or zero area.
    pub degenerate_triangles: usize,
    /// Triangles using the same three vertices as an earlier one.
    pub duplicate_triangles: usize,
    /// Vertices at exactly the same position as an earlier one, merged into it.
    pub merged_vertices: usize,
    /// Edges not shared by exactly two triangles: nonzero means the surface is open
    /// (or non-manifold) and its inside is only approximately defined.
    pub boundary_edges: usize,
}

impl RepairReport {
    pub fn changed_anything(&self) -> bool {
        self.nonfinite_vertices + self.degenerate_triangles + self.duplicate_triangles > 0
    }
}

impl std::fmt::Display for RepairReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} non-finite vertices, {} degenerate and {} duplicate triangles dropped, {} vertices merged, {} open edges",
            self.nonfinite_vertices,
            self.degenerate_triangles,
            self.duplicate_triangles,
            self.merged_vertices,
            self.boundary_edges
        )
    }
}

pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl Mesh {
    pub fn new(vertices: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> Self {
        Mesh {
            vertices,
            triangles,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    pub fn triangle(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// Signed volume by the divergence theorem (positive for outward triangles). For a
    /// union of overlapping parts this counts the overlap twice; the solid voxelization
    /// does not.
    pub fn signed_volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                dot(a, cross(b, c)) / 6.0
            })
            .sum()
    }

    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle(t);
                let n = cross(sub(b, a), sub(c, a));
                0.5 * dot(n, n).sqrt()
            })
            .sum()
    }

    /// Axis-aligned bounds (min, max); `None` for a mesh without vertices.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.vertices.first()?;
        Some(self.vertices.iter().fold((first, first), |(lo, hi), v| {
            (
                [lo[0].min(v[0]), lo[1].min(v[1]), lo[2].min(v[2])],
                [hi[0].max(v[0]), hi[1].max(v[1]), hi[2].max(v[2])],
            )
        }))
    }

    pub fn translate(&mut self, d: Vec3) {
        for v in &mut self.vertices {
            *v = [v[0] + d[0], v[1] + d[1], v[2] + d[2]];
        }
    }

    pub fn scale(&mut self, s: f64) {
        for v in &mut self.vertices {
            *v = [v[0] * s, v[1] * s, v[2] * s];
        }
    }

    /// Applies `f` to every vertex (a rotation, say). A reflection must be followed by
    /// [`Mesh::flip`] to keep triangles outward.
    pub fn map_vertices(&mut self, f: impl Fn(Vec3) -> Vec3) {
        for v in &mut self.vertices {
            *v = f(*v);
        }
    }

    pub fn flip(&mut self) {
        for t in &mut self.triangles {
            t.swap(1, 2);
        }
    }

    /// Moves the centre of the bounding box to the origin.
    pub fn center(&mut self) {
        if let Some((lo, hi)) = self.bounds() {
            self.translate([
                -(lo[0] + hi[0]) / 2.0,
                -(lo[1] + hi[1]) / 2.0,
                -(lo[2] + hi[2]) / 2.0,
            ]);
        }
    }

    /// Adds `other` as another part: the result is their union (they may overlap).
    pub fn append(&mut self, other: &Mesh) {
        let offset = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(
            other
                .triangles
                .iter()
                .map(|t| [t[0] + offset, t[1] + offset, t[2] + offset]),
        );
    }

    /// Drops what no solid can contain (non-finite vertices, degenerate and duplicate
    /// triangles), merges vertices at identical positions (as STL soups need), removes
    /// unused vertices, and counts open edges. Never fails: an unusable mesh comes out
    /// empty, and the report says why.
    pub fn repair(&mut self) -> RepairReport {
        let mut report = RepairReport::default();
        let n = self.vertices.len();

        // Merge exact duplicates; the first occurrence wins, so the result is deterministic.
        let mut canonical = vec![u32::MAX; n];
        let mut seen: HashMap<[u64; 3], u32> = HashMap::new();
        for (i, v) in self.vertices.iter().enumerate() {
            if !v.iter().all(|c| c.is_finite()) {
                report.nonfinite_vertices += 1;
                continue;
            }
            // +0.0 and -0.0 are the same point.
            let key = v.map(|c| if c == 0.0 { 0u64 } else { c.to_bits() });
            let id = *seen.entry(key).or_insert(i as u32);
            if id != i as u32 {
                report.merged_vertices += 1;
            }
            canonical[i] = id;
        }

        let mut kept = Vec::with_capacity(self.triangles.len());
        let mut faces: HashSet<[u32; 3]> = HashSet::new();
        for tri in &self.triangles {
            if tri.iter().any(|&i| i as usize >= n) {
                report.degenerate_triangles += 1;
                continue;
            }
            let t = tri.map(|i| canonical[i as usize]);
            if t.contains(&u32::MAX) {
                continue; // uses a non-finite vertex: counted with the vertex
            }
            if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                report.degenerate_triangles += 1;
                continue;
            }
            let [a, b, c] = t.map(|i| self.vertices[i as usize]);
            let normal = cross(sub(b, a), sub(c, a));
            if dot(normal, normal) == 0.0 {
                report.degenerate_triangles += 1;
                continue;
            }
            let mut sorted = t;
            sorted.sort_unstable();
            if !faces.insert(sorted) {
                report.duplicate_triangles += 1;
                continue;
            }
            kept.push(t);
        }

        // Re-index to the vertices still in use, in first-use order.
        let mut remap = vec![u32::MAX; n];
        let mut vertices = Vec::new();
        for t in &mut kept {
            for i in t.iter_mut() {
                if remap[*i as usize] == u32::MAX {
                    remap[*i as usize] = vertices.len() as u32;
                    vertices.push(self.vertices[*i as usize]);
                }
                *i = remap[*i as usize];
            }
        }
        self.vertices = vertices;
        self.triangles = kept;
        report.boundary_edges = self.boundary_edges();
        report
    }

    /// Edges not shared by exactly two triangles (0 for a closed manifold surface).
    pub fn boundary_edges(&self) -> usize {
        let mut uses: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *uses.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        uses.values().filter(|&&c| c != 2).count()
    }

    /// Flattened coordinates, for Arrow columns.
    pub fn flat_vertices(&self) -> Vec<f64> {
        self.vertices.iter().flatten().copied().collect()
    }

    pub fn flat_triangles(&self) -> Vec<u32> {
        self.triangles.iter().flatten().copied().collect()
    }

    /// The inverse of [`Mesh::flat_vertices`] and [`Mesh::flat_triangles`].
    pub fn from_flat(vertices: &[f64], triangles: &[u32]) -> Result<Mesh, String> {
        if vertices.len() % 3 != 0 || triangles.len() % 3 != 0 {
            return Err(format!(
                "{} coordinates and {} indices are not whole triples",
                vertices.len(),
                triangles.len()
            ));
        }
        let n = vertices.len() / 3;
        if let Some(bad) = triangles.iter().find(|&&i| i as usize >= n) {
            return Err(format!(
                "triangle index {bad} is out of range for {n} vertices"
            ));
        }
        Ok(Mesh {
            vertices: vertices
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
            triangles: triangles
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tetra() -> Mesh {
        Mesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        )
    }

    #[test]
    fn tetrahedron_volume_and_closedness() {
        let m = tetra();
        assert!((m.signed_volume() - 1.0 / 6.0).abs() < 1e-15);
        assert_eq!(m.boundary_edges(), 0);
    }

    #[test]
    fn repair_drops_junk_and_counts_it() {
        let mut m = tetra();
        m.vertices.push([f64::NAN, 0.0, 0.0]);
        m.vertices.push([1.0, 0.0, 0.0]); // duplicate of vertex 1
        m.triangles.push([0, 4, 1]); // uses NaN
        m.triangles.push([0, 0, 1]); // repeated index
        m.triangles.push([0, 1, 9]); // out of range
        m.triangles.push([1, 2, 3]); // duplicate
        m.triangles.push([5, 2, 3]); // duplicate after merging 5 into 1
        let report = m.repair();
        assert_eq!(report.nonfinite_vertices, 1);
        assert_eq!(report.degenerate_triangles, 2);
        assert_eq!(report.duplicate_triangles, 2);
        assert_eq!(report.merged_vertices, 1);
        assert_eq!(report.boundary_edges, 0);
        assert_eq!(m.triangles.len(), 4);
        assert_eq!(m.vertices.len(), 4);
    }

    #[test]
    fn repair_of_only_nan_vertices_gives_empty_mesh() {
        let mut m = Mesh::new(vec![[f64::NAN; 3]; 3], vec![[0, 1, 2]]);
        let report = m.repair();
        assert!(m.is_empty());
        assert_eq!(report.nonfinite_vertices, 3);
    }
}
