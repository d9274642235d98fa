//! Bit-packed m³ occupancy grids on a metric box.

use crate::mesh::Vec3;

/// Where a grid sits in the object frame: an axis-aligned cube of `size`³ voxels of edge
/// `voxel` metres whose minimum corner is `origin`. Voxel (x, y, z) is the cube
/// `origin + [x, x+1) × [y, y+1) × [z, z+1)` (in voxel units); it is occupied by a solid
/// when its centre lies inside.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSpec {
    pub size: usize,
    pub origin: Vec3,
    pub voxel: f64,
}

impl GridSpec {
    /// A cube of edge `extent` metres centred on the origin.
    pub fn centred(size: usize, extent: f64) -> Self {
        GridSpec {
            size,
            origin: [-extent / 2.0; 3],
            voxel: extent / size as f64,
        }
    }

    /// A voxel's volume in cm³.
    pub fn voxel_cm3(&self) -> f64 {
        (self.voxel * 100.0).powi(3)
    }

    /// Grid coordinates (in voxel units) of a point in metres.
    pub fn to_grid(&self, p: Vec3) -> Vec3 {
        [
            (p[0] - self.origin[0]) / self.voxel,
            (p[1] - self.origin[1]) / self.voxel,
            (p[2] - self.origin[2]) / self.voxel,
        ]
    }

    /// The centre of voxel (x, y, z) in metres.
    pub fn centre(&self, x: usize, y: usize, z: usize) -> Vec3 {
        [
            self.origin[0] + (x as f64 + 0.5) * self.voxel,
            self.origin[1] + (y as f64 + 0.5) * self.voxel,
            self.origin[2] + (z as f64 + 0.5) * self.voxel,
        ]
    }

    /// The grid of the voxels whose centres satisfy `keep`.
    pub fn grid_where(&self, mut keep: impl FnMut(Vec3) -> bool) -> VoxelGrid {
        let mut grid = VoxelGrid::new(self.size);
        for z in 0..self.size {
            for y in 0..self.size {
                for x in 0..self.size {
                    if keep(self.centre(x, y, z)) {
                        grid.set(x, y, z);
                    }
                }
            }
        }
        grid
    }
}

/// An m³ occupancy grid. Voxel (x, y, z) is bit `x + m·(y + m·z)`; bytes hold bits
/// least significant first, so `numpy.unpackbits(b, bitorder="little").reshape(m, m, m)`
/// gives an array indexed `[z, y, x]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VoxelGrid {
    size: usize,
    words: Vec<u64>,
}

impl VoxelGrid {
    pub fn new(size: usize) -> Self {
        VoxelGrid {
            size,
            words: vec![0; (size * size * size).div_ceil(64)],
        }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn len(&self) -> usize {
        self.size * self.size * self.size
    }

    pub fn is_empty(&self) -> bool {
        self.count() == 0
    }

    fn index(&self, x: usize, y: usize, z: usize) -> usize {
        debug_assert!(x < self.size && y < self.size && z < self.size);
        x + self.size * (y + self.size * z)
    }

    pub fn get(&self, x: usize, y: usize, z: usize) -> bool {
        let i = self.index(x, y, z);
        self.words[i / 64] >> (i % 64) & 1 == 1
    }

    pub fn set(&mut self, x: usize, y: usize, z: usize) {
        let i = self.index(x, y, z);
        self.words[i / 64] |= 1 << (i % 64);
    }

    /// Occupied voxels.
    pub fn count(&self) -> usize {
        self.words.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// Voxels occupied in both grids (sizes must match).
    pub fn intersection_count(&self, other: &VoxelGrid) -> usize {
        assert_eq!(self.size, other.size, "grids of different sizes");
        self.words
            .iter()
            .zip(&other.words)
            .map(|(a, b)| (a & b).count_ones() as usize)
            .sum()
    }

    /// Adds the voxels of `other` (sizes must match).
    pub fn union_with(&mut self, other: &VoxelGrid) {
        assert_eq!(self.size, other.size, "grids of different sizes");
        for (a, b) in self.words.iter_mut().zip(&other.words) {
            *a |= b;
        }
    }

    /// Voxels occupied in either grid.
    pub fn union_count(&self, other: &VoxelGrid) -> usize {
        assert_eq!(self.size, other.size, "grids of different sizes");
        self.words
            .iter()
            .zip(&other.words)
            .map(|(a, b)| (a | b).count_ones() as usize)
            .sum()
    }

    /// The packed bytes (length ⌈m³/8⌉), as stored in Arrow.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut bytes: Vec<u8> = self.words.iter().flat_map(|w| w.to_le_bytes()).collect();
        bytes.truncate(self.len().div_ceil(8));
        bytes
    }

    pub fn from_bytes(size: usize, bytes: &[u8]) -> Result<Self, String> {
        let mut grid = VoxelGrid::new(size);
        if bytes.len() != grid.len().div_ceil(8) {
            return Err(format!(
                "a {size}³ grid takes {} bytes, not {}",
                grid.len().div_ceil(8),
                bytes.len()
            ));
        }
        for (w, chunk) in grid.words.iter_mut().zip(bytes.chunks(8)) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            *w = u64::from_le_bytes(word);
        }
        Ok(grid)
    }

    /// Occupied voxels as (x, y, z), in bit order.
    pub fn occupied(&self) -> impl Iterator<Item = [usize; 3]> + '_ {
        let m = self.size;
        self.words.iter().enumerate().flat_map(move |(wi, &w)| {
            (0..64).filter(move |b| w >> b & 1 == 1).map(move |b| {
                let i = wi * 64 + b;
                [i % m, (i / m) % m, i / (m * m)]
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_round_trip_and_bit_order() {
        let mut g = VoxelGrid::new(5);
        g.set(1, 0, 0);
        g.set(4, 4, 4);
        let bytes = g.to_bytes();
        assert_eq!(bytes.len(), 16);
        assert_eq!(bytes[0], 0b10);
        assert_eq!(VoxelGrid::from_bytes(5, &bytes).unwrap(), g);
        assert_eq!(g.occupied().collect::<Vec<_>>(), vec![[1, 0, 0], [4, 4, 4]]);
        assert!(VoxelGrid::from_bytes(5, &bytes[1..]).is_err());
    }
}
