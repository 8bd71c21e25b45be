//! esvo: efficient sparse voxel octrees (Laine & Karras 2010).
//!
//! Data flows one way: [`mesh`] → `build` → [`octree`] (the format) → ray casters → images.
//! The octree bytes defined in [`octree`] are the contract every ray caster reads.

pub mod bench;
pub mod build;
pub mod compare;
pub mod contour;
pub mod cpu_trace;
pub mod demo;
pub mod dxt;

pub mod mesh;
pub mod octree;
pub mod render;
