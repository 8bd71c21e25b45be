//! Pinhole cameras in the mesh's world coordinates, and their rays in octree space.

use std::path::Path;

use glam::{DVec3, Vec3};

use crate::cpu_trace::Ray;
use crate::octree::transform::Transform;

/// A camera in world coordinates (the same numbers frame a mesh and its octree).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    pub eye: [f64; 3],
    pub look_at: [f64; 3],
    #[serde(default = "default_up")]
    pub up: [f64; 3],
    /// Vertical field of view in degrees.
    #[serde(default = "default_fov")]
    pub fov: f64,
}

fn default_up() -> [f64; 3] {
    [0.0, 1.0, 0.0]
}
fn default_fov() -> f64 {
    60.0
}

impl Camera {
    /// A view of the whole cube that `t` maps to world space, from the front, a little above.
    pub fn framing(t: &Transform) -> Camera {
        let c = DVec3::from_array(t.min) + DVec3::splat(t.size * 0.5);
        let dir = DVec3::new(0.45, 0.35, 1.0).normalize();
        let fov: f64 = 50.0;
        let dist = t.size * 0.5 * 3f64.sqrt() / (fov.to_radians() * 0.5).sin();
        Camera {
            eye: (c + dir * dist).to_array(),
            look_at: c.to_array(),
            up: default_up(),
            fov,
        }
    }

    /// Read `{"eye": [x,y,z], "look_at": [x,y,z], "up": [x,y,z], "fov": deg}`.
    pub fn from_json(path: &Path) -> Result<Camera, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let c: Camera =
            serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        c.check().map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(c)
    }

    /// Reject cameras that cannot give rays.
    pub fn check(&self) -> Result<(), String> {
        let (e, l, u) = (
            DVec3::from_array(self.eye),
            DVec3::from_array(self.look_at),
            DVec3::from_array(self.up),
        );
        if !(e.is_finite() && l.is_finite() && u.is_finite()) {
            return Err("camera vectors must be finite".into());
        }
        if (l - e).length_squared() == 0.0 || (l - e).cross(u).length_squared() == 0.0 {
            return Err("eye, look-at and up must not be collinear".into());
        }
        if !(self.fov > 0.0 && self.fov < 180.0) {
            return Err(format!("fov {} outside (0, 180) degrees", self.fov));
        }
        Ok(())
    }
}

/// Rays of one image in octree space: unit directions, t in octree units.
#[derive(Clone, Copy, Debug)]
pub struct RayGen {
    origin: Vec3,
    forward: DVec3,
    right: DVec3,
    up: DVec3,
    width: u32,
    height: u32,
    /// Size of a pixel at unit distance (octree units per octree unit of t).
    pub pixel_angle: f32,
    /// World units per octree unit.
    pub scale: f64,
}

impl RayGen {
    pub fn new(cam: &Camera, t: &Transform, width: u32, height: u32) -> RayGen {
        let o = t.to_octree(cam.eye);
        let f = (DVec3::from_array(cam.look_at) - DVec3::from_array(cam.eye)).normalize();
        let r = f.cross(DVec3::from_array(cam.up)).normalize();
        let u = r.cross(f);
        let tan = (cam.fov.to_radians() * 0.5).tan();
        RayGen {
            origin: DVec3::from_array(o).as_vec3(),
            forward: f,
            right: r * tan * width as f64 / height as f64,
            up: u * tan,
            width,
            height,
            pixel_angle: (2.0 * tan / height as f64) as f32,
            scale: t.size,
        }
    }

    /// The eye in octree space, every ray's origin.
    pub fn origin(&self) -> Vec3 {
        self.origin
    }

    /// The image's width and height in pixels.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The ray through image point (x, y) in pixels (pixel centres at +0.5); `lod` is the
    /// footprint in pixels at which voxels stop refining (0: none).
    pub fn ray(&self, x: f64, y: f64, lod: f32) -> Ray {
        self.ray_from(self.column(x), self.row(y), lod)
    }

    /// The part of a ray direction that depends on the image column `x` (in pixels): a
    /// renderer computes it once per column.
    pub fn column(&self, x: f64) -> DVec3 {
        let sx = 2.0 * x / self.width as f64 - 1.0;
        self.forward + self.right * sx
    }

    /// The part of a ray direction that depends on the image row `y` (in pixels).
    pub fn row(&self, y: f64) -> DVec3 {
        let sy = 1.0 - 2.0 * y / self.height as f64;
        self.up * sy
    }

    /// The unit directions of a 4×4 block of rays, lane `l` = `columns[l % 4] + rows[l / 4]`
    /// normalised: the same bits as [`RayGen::ray_from`]'s direction (the same IEEE
    /// operations in the same order: `glam`'s `normalize` is `v · (1 / √((x·x + y·y) + z·z))`),
    /// computed lane by lane over arrays so that the compiler can vectorise the square roots
    /// and divisions, which dominate ray setup.
    pub fn block_dirs(columns: &[DVec3; 4], rows: &[DVec3; 4]) -> [Vec3; 16] {
        let (mut x, mut y, mut z) = ([0.0f64; 16], [0.0f64; 16], [0.0f64; 16]);
        for l in 0..16 {
            let v = columns[l % 4] + rows[l / 4];
            (x[l], y[l], z[l]) = (v.x, v.y, v.z);
        }
        let mut r = [0.0f64; 16];
        for l in 0..16 {
            r[l] = 1.0 / (x[l] * x[l] + y[l] * y[l] + z[l] * z[l]).sqrt();
        }
        std::array::from_fn(|l| {
            Vec3::new(
                (x[l] * r[l]) as f32,
                (y[l] * r[l]) as f32,
                (z[l] * r[l]) as f32,
            )
        })
    }

    /// The ray from `origin` along unit `dir` with this generator's footprint for `lod`.
    pub fn ray_along(&self, dir: Vec3, lod: f32) -> Ray {
        let mut ray = Ray::new(self.origin, dir);
        ray.dir_size = self.pixel_angle * lod;
        ray
    }

    /// What a device needs to generate the same directions as [`RayGen::ray`]
    /// (`shaders/raygen.wgsl`): forward, right and up (xyz each, right and up scaled by the
    /// field of view), then the width and height, as f64.
    pub fn basis(&self) -> [f64; 11] {
        let (f, r, u) = (self.forward, self.right, self.up);
        [
            f.x,
            f.y,
            f.z,
            r.x,
            r.y,
            r.z,
            u.x,
            u.y,
            u.z,
            self.width as f64,
            self.height as f64,
        ]
    }

    /// [`RayGen::ray`] from its [`RayGen::column`] and [`RayGen::row`] parts.
    pub fn ray_from(&self, column: DVec3, row: DVec3, lod: f32) -> Ray {
        self.ray_along((column + row).normalize().as_vec3(), lod)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_directions_have_the_bits_of_ray_from() {
        let t = Transform {
            min: [-3.0, 1e6, -2.5],
            size: 7.0,
        };
        for (cam, (w, h)) in [
            (Camera::framing(&t), (1024, 768)),
            (
                Camera {
                    eye: [0.1, 1e6 + 2.0, 0.3],
                    look_at: [1.0, 1e6, 0.0],
                    up: [0.0, 1.0, 0.0],
                    fov: 170.0,
                },
                (37, 5),
            ),
        ] {
            let gen = RayGen::new(&cam, &t, w, h);
            for (bx, by) in [(0, 0), (4, 0), (w - 4, h - 4), (w / 2, h / 3)] {
                let columns = std::array::from_fn(|i| gen.column((bx + i as u32) as f64 + 0.5));
                let rows = std::array::from_fn(|j| gen.row((by + j as u32) as f64 + 0.5));
                for (l, d) in RayGen::block_dirs(&columns, &rows).iter().enumerate() {
                    let want = gen.ray_from(columns[l % 4], rows[l / 4], 1.0);
                    assert_eq!(
                        d.to_array().map(f32::to_bits),
                        want.dir.to_array().map(f32::to_bits),
                        "lane {l} of block ({bx}, {by})"
                    );
                    let r = gen.ray_along(*d, 1.0);
                    assert_eq!((r.origin, r.dir_size), (want.origin, want.dir_size));
                }
            }
        }
    }
}
