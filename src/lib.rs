//! esvo: efficient sparse voxel octrees (Laine & Karras 2010).
//!
//! Data flows one way: [`mesh`] → `build` → [`octree`] (the format) → ray casters → images.
//! The octree bytes defined in [`octree`] are the contract every ray caster reads.
//!
//! ```
//! use esvo::cpu_trace::{trace, Ray, TraceOptions};
//! use esvo::octree::{layout, validate::validate};
//! use esvo::shapes;
//! use glam::{DVec3, Vec3};
//!
//! // A sphere octree made in code, laid out, validated, and hit by a ray along -z.
//! let sphere = shapes::Sphere { center: DVec3::splat(0.5), radius: 0.3 };
//! let tree = shapes::generate(&sphere, shapes::ShapeOptions::new(6));
//! let octree = layout(&tree, Default::default()).unwrap();
//! validate(&octree).unwrap();
//! let hit = trace(&octree, &Ray::new(Vec3::new(1.5, 1.5, 3.0), -Vec3::Z), &TraceOptions::default());
//! assert!((hit.unwrap().t - 1.2).abs() < 0.05);
//! ```

pub mod bench;
pub mod build;
pub mod compare;
pub mod contour;
pub mod cpu_trace;
pub mod demo;
pub mod dxt;
pub mod gpu_trace;
pub mod interface;
pub mod io;
pub mod mesh;
pub mod octree;
pub mod render;
pub mod shapes;
pub mod srgb;
pub mod stream;
#[cfg(test)]
mod test_rng;
pub mod view;
pub mod wgpu_trace;
