//! Shared geometry for volgrasp's stages: meshes and their repair, primitive solids, mesh
//! file IO, bit-packed voxel grids, exact solid voxelization, pinhole depth cameras and
//! rasterized depth, point clouds with Chamfer distance and rigid alignment, and export to
//! formats other tools read.

pub mod align;
pub mod camera;
pub mod cloud;
pub mod export;
pub mod grid;
pub mod io;
pub mod mesh;
pub mod nearest;
pub mod raster;
pub mod render;
pub mod shapes;
pub mod voxelize;

pub use camera::Camera;
pub use grid::{GridSpec, VoxelGrid};
pub use mesh::{Mesh, RepairReport, Vec3};
