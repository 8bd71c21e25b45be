//! Where the octree sits in the world: [`Transform`] maps octree space [1, 2]^3 to the mesh's
//! coordinates, and [`fit_transform`] chooses it for a mesh's bounds (the builder and the
//! triangle baseline both place a mesh with it, so their images line up).

use glam::DVec3;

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
pub fn fit_transform(
    min: impl Into<DVec3>,
    max: impl Into<DVec3>,
) -> Result<Transform, ZeroExtent> {
    let (min, max) = (min.into(), max.into());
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

/// The octree cube of a mesh with bounds `bounds` ([`fit_transform`]) and the map from its
/// world-space positions into the unit cube `[0, 1)^3` of that octree. `origin` (the mesh's
/// `Mesh::origin`) is subtracted first, in f64, and the cube is fitted to the bounds relative to
/// it, so the unit coordinates depend only on the mesh's shape and size, not on how far it is
/// from the world origin: a mesh moved by a multiple of its coordinates' spacing maps to the
/// same unit coordinates bit for bit. The builder and the triangle baseline both use it.
pub fn mesh_space(
    bounds: (DVec3, DVec3),
    origin: DVec3,
) -> Result<(Transform, impl Fn(DVec3) -> DVec3), ZeroExtent> {
    let rel = fit_transform(bounds.0 - origin, bounds.1 - origin)?;
    let (mut rel_min, size) = (DVec3::from_array(rel.min), rel.size);
    if origin != DVec3::ZERO {
        // The cube's corner on a grid of about size / 2^24 (far inside the margin), so that
        // for coordinates that f64 holds exactly the world corner is exact too; then the
        // corner as stored, minus the origin, is what positions are measured from, so a camera
        // in world coordinates (Transform::to_octree) sees exactly the geometry that was built.
        let grid = (size.log2().floor() - 24.0).exp2();
        rel_min = (rel_min / grid).floor() * grid;
        rel_min = (origin + rel_min) - origin;
    }
    let transform = Transform {
        min: (origin + rel_min).to_array(),
        size,
    };
    Ok((transform, move |p: DVec3| ((p - origin) - rel_min) / size))
}
