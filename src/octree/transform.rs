//! Where the octree sits in the world: [`Transform`] maps octree space [1, 2]^3 to the mesh's
//! coordinates, and [`fit_transform`] chooses it for a mesh's bounds (the builder and the
//! triangle baseline both place a mesh with it, so their images line up).

use glam::{DVec3, Vec3};

/// The map from octree space [1,2]^3 to the mesh's world: `world = min + (p - 1) * size`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Transform {
    pub min: [f64; 3],
    pub size: f64,
}

impl Default for Transform {
    fn default() -> Self {
        Transform {
            min: [0.0; 3],
            size: 1.0,
        }
    }
}

impl Transform {
    pub fn to_world(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| self.min[i] + (p[i] - 1.0) * self.size)
    }
    pub fn to_octree(&self, w: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| (w[i] - self.min[i]) / self.size + 1.0)
    }
}

/// A mesh whose bounds are one point (or not finite) has no cube to fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("the mesh has no extent (all vertices at one point)")]
pub struct ZeroExtent;

/// The cube that holds the mesh: its largest extent, centred, with a small margin so that no
/// vertex lies on the octree boundary.
pub fn fit_transform(min: Vec3, max: Vec3) -> Result<Transform, ZeroExtent> {
    let (min, max) = (min.as_dvec3(), max.as_dvec3());
    let extent = (max - min).max_element();
    if !(extent > 0.0 && extent.is_finite()) {
        return Err(ZeroExtent);
    }
    let size = extent * (1.0 + 1.0 / 1024.0);
    let centre = (min + max) * 0.5;
    Ok(Transform {
        min: (centre - DVec3::splat(size * 0.5)).to_array(),
        size,
    })
}
