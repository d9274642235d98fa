//! Exact nearest-neighbour search over a fixed cloud, built for Chamfer sums.
//!
//! A Chamfer sum asks for the nearest neighbour of every point of one cloud in another,
//! and the two clouds are usually some distance apart (different objects, or one object
//! before alignment). Three things make these queries cheap:
//!
//! - every node of the tree keeps the tight bounding box of its points, a much better
//!   lower bound for a far query than a split plane;
//! - queries are answered [`BLOCK`] at a time, one per SIMD lane: one descent of the tree
//!   serves a block of nearby points, a node is skipped when its box is no nearer to any
//!   of them than that point's best so far, and each leaf reached is compared with the
//!   whole block in branch-free loops the compiler vectorizes. Callers pass points in a
//!   spatially coherent order, such as [`Index::ordered`] of their own cloud, so that a
//!   block's points are close;
//! - those loops are compiled for AVX-512 and AVX2 as well, picked at run time. Each lane
//!   computes the same IEEE operations in the same order (no fused multiply-add), so the
//!   answers are the same bits on every path.
//!
//! The answers are exact: only nodes that cannot hold a nearer point are skipped.

use crate::Vec3;

/// Points a leaf holds at most.
const LEAF: usize = 16;
/// Queries answered together: eight f64 lanes are one AVX-512 register.
const BLOCK: usize = 8;

struct Node {
    min: Vec3,
    max: Vec3,
    /// The node's points are `ordered[start..end]`.
    start: u32,
    end: u32,
    /// The right child's node index; the left child is the next node. 0 for a leaf.
    right: u32,
    /// The axis the children were split on, and the middle of the gap between them.
    axis: u32,
    split: f64,
}

/// A cloud's points in tree order with the tree over them.
pub struct Index {
    ordered: Vec<Vec3>,
    /// `original[i]`: the index, in the cloud given to [`Index::new`], of `ordered[i]`.
    original: Vec<u32>,
    nodes: Vec<Node>,
}

impl Index {
    /// Builds the tree: each node splits its points at the median of its box's longest
    /// side, down to leaves of at most `LEAF` points. Panics on more than `u32::MAX` points.
    pub fn new(points: &[Vec3]) -> Self {
        let n = u32::try_from(points.len()).expect("a cloud of at most u32::MAX points");
        let mut items: Vec<(Vec3, u32)> = points.iter().copied().zip(0..n).collect();
        let mut nodes = Vec::with_capacity(2 * points.len() / LEAF + 1);
        if !items.is_empty() {
            build(&mut items, 0, &mut nodes);
        }
        Index {
            ordered: items.iter().map(|(p, _)| *p).collect(),
            original: items.iter().map(|(_, i)| *i).collect(),
            nodes,
        }
    }

    /// The points in tree order: neighbours in this order are neighbours in space.
    pub fn ordered(&self) -> &[Vec3] {
        &self.ordered
    }

    /// For each of `points`: the index (in the cloud given to [`Index::new`]) of its
    /// nearest neighbour and the squared distance to it, written to `nearest` (as long as
    /// `points`). Ties go to the neighbour met first. Fastest when consecutive points are
    /// close. Panics on an empty index.
    pub fn nearest_each(&self, points: &[Vec3], nearest: &mut [(usize, f64)]) {
        assert!(
            !self.ordered.is_empty(),
            "a nearest neighbour in an empty cloud"
        );
        assert_eq!(points.len(), nearest.len());
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has just been seen to support the feature.
                return unsafe { self.nearest_each_avx512(points, nearest) };
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: as above.
                return unsafe { self.nearest_each_avx2(points, nearest) };
            }
        }
        self.nearest_each_portable(points, nearest)
    }

    /// The nearest neighbour of one point (see [`Index::nearest_each`]).
    pub fn nearest(&self, p: &Vec3) -> (usize, f64) {
        let mut out = [(0, 0.0)];
        self.nearest_each(std::slice::from_ref(p), &mut out);
        out[0]
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn nearest_each_avx512(&self, points: &[Vec3], nearest: &mut [(usize, f64)]) {
        self.nearest_each_portable(points, nearest)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn nearest_each_avx2(&self, points: &[Vec3], nearest: &mut [(usize, f64)]) {
        self.nearest_each_portable(points, nearest)
    }

    /// Inlined into each of the feature-specific copies above, so its loops are compiled
    /// for each instruction set.
    #[inline(always)]
    fn nearest_each_portable(&self, points: &[Vec3], nearest: &mut [(usize, f64)]) {
        for (block, out) in points.chunks(BLOCK).zip(nearest.chunks_mut(BLOCK)) {
            let (at, best) = self.nearest_block(block);
            for (i, o) in out.iter_mut().enumerate() {
                *o = (self.original[at[i] as usize] as usize, best[i]);
            }
        }
    }

    /// The nearest neighbours of up to `BLOCK` points: their positions in tree order (as
    /// u64, the width of an f64 lane, so that AVX2 blends them as vectors) and their
    /// squared distances.
    #[inline(always)]
    fn nearest_block(&self, block: &[Vec3]) -> ([u64; BLOCK], [f64; BLOCK]) {
        // Lanes past the block's end repeat its first point.
        let mut q = [[0.0; BLOCK]; 3];
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for i in 0..BLOCK {
            let p = block.get(i).unwrap_or(&block[0]);
            for k in 0..3 {
                q[k][i] = p[k];
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
        }
        let mut best = [f64::INFINITY; BLOCK];
        let mut at = [0u64; BLOCK];
        // Nodes still to visit. Each level pops one and pushes two, so the stack holds at
        // most one more than the depth, log2(n / LEAF) + 1: 64 covers any u32 count.
        let mut stack = [0u32; 64];
        let mut depth = 1;
        while depth > 0 {
            depth -= 1;
            let node_at = stack[depth];
            let node = &self.nodes[node_at as usize];
            // Skipped when no lane can find a nearer point in the node's box.
            let mut reach = [0.0; BLOCK];
            for k in 0..3 {
                for i in 0..BLOCK {
                    let e = (node.min[k] - q[k][i]).max(q[k][i] - node.max[k]).max(0.0);
                    reach[i] += e * e;
                }
            }
            if reach
                .iter()
                .zip(&best)
                .fold(true, |all, (r, b)| all & (r >= b))
            {
                continue;
            }
            if node.right == 0 {
                for j in node.start..node.end {
                    let t = &self.ordered[j as usize];
                    for i in 0..BLOCK {
                        let (dx, dy, dz) = (q[0][i] - t[0], q[1][i] - t[1], q[2][i] - t[2]);
                        let d = dx * dx + dy * dy + dz * dz;
                        let closer = d < best[i];
                        best[i] = if closer { d } else { best[i] };
                        at[i] = if closer { j as u64 } else { at[i] };
                    }
                }
                continue;
            }
            let (left, right) = (node_at + 1, node.right);
            // The child on the block's side of the split is searched first, so it goes on
            // the stack last.
            let axis = node.axis as usize;
            if min[axis] + max[axis] <= 2.0 * node.split {
                stack[depth] = right;
                stack[depth + 1] = left;
            } else {
                stack[depth] = left;
                stack[depth + 1] = right;
            }
            depth += 2;
        }
        (at, best)
    }
}

fn build(items: &mut [(Vec3, u32)], start: usize, nodes: &mut Vec<Node>) -> usize {
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    for (p, _) in items.iter() {
        for k in 0..3 {
            min[k] = min[k].min(p[k]);
            max[k] = max[k].max(p[k]);
        }
    }
    let at = nodes.len();
    nodes.push(Node {
        min,
        max,
        start: start as u32,
        end: (start + items.len()) as u32,
        right: 0,
        axis: 0,
        split: 0.0,
    });
    if items.len() > LEAF {
        let axis = (0..3)
            .max_by(|&a, &b| (max[a] - min[a]).total_cmp(&(max[b] - min[b])))
            .expect("three axes");
        let half = items.len() / 2;
        // Ties broken by the original index: the same cloud gives the same tree.
        items.select_nth_unstable_by(half, |a, b| {
            a.0[axis].total_cmp(&b.0[axis]).then(a.1.cmp(&b.1))
        });
        let (left, right) = items.split_at_mut(half);
        build(left, start, nodes);
        let right_at = build(right, start + half, nodes);
        let split = 0.5
            * (left
                .iter()
                .map(|(p, _)| p[axis])
                .fold(f64::NEG_INFINITY, f64::max)
                + right
                    .iter()
                    .map(|(p, _)| p[axis])
                    .fold(f64::INFINITY, f64::min));
        nodes[at].right = right_at as u32;
        nodes[at].axis = axis as u32;
        nodes[at].split = split;
    }
    at
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn squared(p: &Vec3, q: &Vec3) -> f64 {
        (0..3).map(|k| (p[k] - q[k]).powi(2)).sum()
    }

    #[test]
    fn finds_the_same_distance_as_brute_force_on_every_path() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for n in [1, 2, 7, 8, 9, 100, 1000] {
            let cloud: Vec<Vec3> = (0..n)
                .map(|_| [0; 3].map(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let index = Index::new(&cloud);
            // Near, far and duplicate queries, in random order (no coherence to lean on),
            // in blocks of every length.
            let mut queries: Vec<Vec3> = (0..301)
                .map(|_| {
                    let scale = [0.5, 1.0, 10.0][rng.random_range(0..3)];
                    [0; 3].map(|_| rng.random_range(-scale..scale))
                })
                .collect();
            queries.push(cloud[n - 1]);
            let mut found = vec![(0, 0.0); queries.len()];
            index.nearest_each_portable(&queries, &mut found);
            // Every compiled path this CPU can run gives the portable path's answers.
            let mut dispatched = found.clone();
            index.nearest_each(&queries, &mut dispatched);
            assert_eq!(found, dispatched);
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") {
                    let mut avx2 = found.clone();
                    // SAFETY: the CPU has AVX2, just checked.
                    unsafe { index.nearest_each_avx2(&queries, &mut avx2) };
                    assert_eq!(found, avx2, "avx2");
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    let mut avx512 = found.clone();
                    // SAFETY: the CPU has AVX-512F, just checked.
                    unsafe { index.nearest_each_avx512(&queries, &mut avx512) };
                    assert_eq!(found, avx512, "avx512");
                }
            }
            for (q, &(i, d)) in queries.iter().zip(&found) {
                let brute = cloud
                    .iter()
                    .map(|c| squared(q, c))
                    .fold(f64::INFINITY, f64::min);
                assert_eq!(d, brute);
                assert_eq!(squared(q, &cloud[i]), d);
                assert_eq!(index.nearest(q), (i, d));
            }
            assert_eq!(found.last().unwrap().1, 0.0);
        }
    }

    #[test]
    fn keeps_every_point_once_in_tree_order() {
        let cloud: Vec<Vec3> = (0..50).map(|i| [i as f64, (i % 7) as f64, 0.0]).collect();
        let index = Index::new(&cloud);
        let mut seen: Vec<u32> = index.original.clone();
        seen.sort();
        assert_eq!(seen, (0..50).collect::<Vec<_>>());
        for (p, &i) in index.ordered().iter().zip(&index.original) {
            assert_eq!(*p, cloud[i as usize]);
        }
    }
}
