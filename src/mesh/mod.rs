//! Mesh input layer: loads triangle meshes into one flat, world-space, validated representation
//! that the voxeliser consumes.
//!
//! Supported inputs (dispatch on the file extension, case-insensitive, see [`load`]):
//!
//! * **glTF 2.0** (`.gltf`, `.glb`): external, embedded (`data:` URI) and GLB-chunk buffers and
//!   images; every mesh instance of the default scene (or scene 0, or all root nodes when the file
//!   has no scene) with the full node hierarchy applied; primitive modes triangles, strips and fans
//!   (points and lines are skipped with a warning); `POSITION`, `NORMAL` and the `TEXCOORD_n` set
//!   named by the material's base colour texture (or by its `KHR_texture_transform`, which is
//!   applied to the UVs as they are read); `COLOR_0` (float or normalised integer RGB/RGBA,
//!   linear, multiplying the base colour and texture); `baseColorFactor`, `baseColorTexture` with
//!   its sampler's wrap modes, `alphaMode`/`alphaCutoff`. Other textures (normal, ORM, emissive)
//!   are not decoded. Node transforms (`matrix`, or `translation`/`rotation`/`scale`) are read
//!   from the JSON text in f64 (the `gltf` crate keeps them as f32) and composed in f64, so a
//!   node 1e7 units from the origin places its mesh to the precision the file writes.
//!   `KHR_mesh_quantization` works
//!   (integer attributes are read); compressed geometry (Draco, meshopt) is rejected.
//! * **Wavefront OBJ + MTL** (`.obj`), own parser: `Kd`, `map_Kd`, `d` (or `Tr` as `1 - Tr`
//!   when `d` is absent), `map_d`, and height maps for displacement (`disp`, else `bump` or
//!   `map_bump`, see [`HeightMap`]); positions in f64, read straight into the mesh (one f64
//!   copy of the vertex data; `tobj` kept two, and more than that again in face lists); quads
//!   and n-gons are triangulated exactly (see below). The MTL parser understands `-clamp on` and
//!   skips the other `-option`s. A
//!   pre-pass checks every face index first, so errors name the line and face
//!   (`scene.obj: line 9: face 4: vertex index 2001 out of range (2000 vertices)`).
//! * **PLY** (`.ply`): ASCII, binary little- and big-endian, hand-written parser: `x y z`,
//!   optional `nx ny nz` and `u v`/`s t`, optional vertex colours `red green blue [alpha]`
//!   (integers normalised by their type's maximum, floats as 0..1; RGB taken as sRGB-encoded
//!   like texels and decoded to linear, alpha linear), `vertex_indices` lists triangulated
//!   exactly (see below), optional `comment TextureFile` texture.
//!
//! Polygons (OBJ faces and PLY lists with more than three vertices): see [`polygon`]. Convex
//! ones become the fan from their first vertex; others are projected onto the plane of their
//! Newell normal and get a constrained Delaunay triangulation (`spade`) with the boundary as
//! constraint edges, keeping the triangles inside, so the area is exact and nothing outside is
//! covered. Self-intersecting or degenerate polygons fall back to the fan with a warning
//! ([`LoadReport::polygons_fallback`]).
//!
//! Conventions:
//!
//! * Positions are in world space, f64 (glTF node transforms applied; a transform with a
//!   negative determinant flips the winding so faces keep their orientation). Consumers subtract
//!   [`Mesh::origin`] in f64 before rounding anything, so precision follows the mesh's size and
//!   not its distance from the world origin.
//! * Normals are unit length. Missing normals are replaced by *geometric* ones: area-weighted
//!   averages of the normals of the triangles sharing a vertex. Vertices that are shared by index
//!   therefore get smooth normals (OBJ/PLY without normals); input whose vertices are not shared
//!   gets per-face normals. glTF primitives without `NORMAL` are de-indexed first, so they get
//!   flat per-face normals as the glTF specification asks. A vertex whose adjacent triangles'
//!   normals cancel out gets `+Z`.
//! * UVs: `(0, 0)` is the top-left corner of the image (glTF's convention). OBJ and PLY store `v`
//!   from the bottom, so they are converted with `v' = 1 - v`. Missing UVs are zero.
//! * Colours are linear RGBA. glTF `baseColorFactor` is linear by specification; OBJ `Kd` and `d`
//!   are taken as linear too. Colour texture texels are sRGB-encoded bytes and are decoded to
//!   linear before any filtering; alpha is linear. With a texture, the colour of a point is
//!   `base_color * texel` (for OBJ this follows the MTL specification: `map_Kd` is multiplied by
//!   `Kd`). `map_d` becomes [`Material::alpha_texture`] (its alpha channel when it has a
//!   non-opaque one, else its luminance) with [`AlphaMode::Mask`]`(0.5)`; `d < 1` without
//!   `map_d` gives [`AlphaMode::Blend`].
//! * Degenerate triangles (repeated indices, or zero area computed in double precision) are
//!   dropped and counted in [`LoadReport::degenerate_skipped`] (PLY faces with fewer than three
//!   vertices are counted there as well).
//! * Referenced files (MTL, textures, glTF buffers and images) are looked up relative to the file
//!   that names them; backslashes are treated as separators, and when the exact path does not
//!   exist a case-insensitive match and finally the bare file name next to the referring file are
//!   tried. A missing MTL or texture is a warning (the material colour is used) unless
//!   [`LoadOptions::strict`] is set; a missing glTF buffer is always an error.
//!
//! No input makes the loaders panic: every count read from a file is checked against the file
//! size before anything is allocated from it, the known panics of the `gltf` crate
//! are avoided by checking their input first, and all errors are [`MeshError`]s that name the
//! file and the offending element. As a last line of defence [`load`] also catches panics.

use glam::{DVec3, Vec2, Vec3, Vec4};
use std::fmt;
use std::path::{Path, PathBuf};

pub mod displace;
mod gltf;
mod obj;
mod ply;
mod polygon;
mod texture;
mod util;

#[cfg(test)]
mod tests;

pub use texture::{Texture, Wrap};

/// A triangle: three vertex indices (counter-clockwise seen from the front) and a material index.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Triangle {
    pub v: [u32; 3],
    pub material: u32,
}

/// How a material's alpha is interpreted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AlphaMode {
    /// Alpha is ignored.
    Opaque,
    /// Points with alpha below the cutoff are not part of the surface.
    Mask(f32),
    /// Alpha is a coverage / transparency value.
    Blend,
}

/// A surface material.
#[derive(Clone, Debug, PartialEq)]
pub struct Material {
    pub name: String,
    /// Linear RGBA factor, multiplied with the texture when there is one.
    pub base_color: Vec4,
    /// Colour (and alpha) texture, an index into [`Mesh::textures`].
    pub texture: Option<u32>,
    /// Separate alpha texture (OBJ `map_d`); its alpha channel multiplies the alpha.
    pub alpha_texture: Option<u32>,
    pub alpha_mode: AlphaMode,
    /// Height map for displacement (OBJ `disp`, or `bump`/`map_bump`; see [`displace`]).
    pub height: Option<HeightMap>,
}

/// A material's height map: the height at a surface point is `offset + gain * texel`, the texel
/// being the map's bilinear luminance (linear, 0..1) at the point's UV; [`displace`] moves the
/// point along its interpolated normal by height × the displacement scale (world units).
///
/// OBJ `disp -mm base gain file` gives offset `base`, gain `gain` (defaults 0 and 1); `bump -bm
/// mult file` (or `map_bump`), read when there is no `disp`, gives gain `mult` (default 1) and
/// offset `-mult / 2`, so a bump map's mid-grey stays on the triangles.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeightMap {
    /// An index into [`Mesh::textures`].
    pub texture: u32,
    pub offset: f32,
    pub gain: f32,
}

impl Default for Material {
    /// Opaque white, named `default`.
    fn default() -> Self {
        Material {
            name: "default".to_string(),
            base_color: Vec4::ONE,
            texture: None,
            alpha_texture: None,
            alpha_mode: AlphaMode::Opaque,
            height: None,
        }
    }
}

/// What happened during a load that did not stop it (`esvo build --json` prints it as
/// `reader`, see docs/CLI.md).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LoadReport {
    /// Faces with more than three vertices (OBJ, PLY) that were triangulated.
    pub polygons_triangulated: usize,
    /// Of those, the non-convex ones triangulated exactly (constrained Delaunay, `spade`).
    pub polygons_nonconvex: usize,
    /// Of those, the self-intersecting or degenerate ones that fell back to a fan from their
    /// first vertex (each also has a warning).
    pub polygons_fallback: usize,
    /// Triangles dropped because they have repeated indices or zero area.
    pub degenerate_skipped: usize,
    /// Vertex colours (glTF `COLOR_0`, PLY `red`/`green`/`blue`) were read and are used.
    pub vertex_colors: bool,
    /// glTF materials whose `KHR_texture_transform` was applied to the texture coordinates.
    pub texture_transforms: usize,
    /// The world-space point subtracted (in f64) from every position before anything is
    /// rounded: [`Mesh::origin`].
    pub offset_removed: [f64; 3],
    /// Human-readable notes: missing textures, skipped primitives, ignored features (not in
    /// the JSON report: `esvo build --json` lists them in its `warnings`).
    #[serde(skip)]
    pub warnings: Vec<String>,
}

/// Options for [`load`].
#[derive(Clone, Copy, Debug, Default)]
pub struct LoadOptions {
    /// A missing or undecodable MTL file or texture is an error instead of a warning with a
    /// fallback to the material colour.
    pub strict: bool,
    /// Read the materials' height maps (OBJ `disp`, `bump`, `map_bump`) for displacement
    /// ([`displace`]); without, those statements are skipped.
    pub height_maps: bool,
}

/// A loaded, validated triangle mesh.
#[derive(Clone)]
pub struct Mesh {
    /// World-space positions, all finite, in double precision as read (coordinates far from
    /// the origin keep their digits; the builder subtracts [`Mesh::origin`] before rounding).
    pub positions: Vec<DVec3>,
    /// Unit normals, one per vertex.
    pub normals: Vec<Vec3>,
    /// UVs, one per vertex; `(0, 0)` is the top-left of the image. All zero when absent.
    pub uvs: Vec<Vec2>,
    /// Linear RGBA vertex colours, one per vertex, when the file has them (glTF `COLOR_0`,
    /// PLY colour properties); they multiply the material colour.
    pub colors: Option<Vec<Vec4>>,
    /// Non-degenerate triangles; every index is in range.
    pub triangles: Vec<Triangle>,
    /// At least one material; every triangle's material index is in range.
    pub materials: Vec<Material>,
    pub textures: Vec<Texture>,
    /// Axis-aligned bounds `(min, max)` of the vertices used by the triangles.
    pub bounds: (DVec3, DVec3),
    pub report: LoadReport,
}

impl fmt::Debug for Mesh {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Mesh")
            .field("vertices", &self.positions.len())
            .field("triangles", &self.triangles.len())
            .field("materials", &self.materials)
            .field("textures", &self.textures)
            .field("bounds", &self.bounds)
            .field("report", &self.report)
            .finish()
    }
}

/// Errors of [`load`]. Every variant names the file and the element it is about.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read (missing, unreadable).
    #[error("{}: cannot read file: {source}", .file.display())]
    Io {
        file: PathBuf,
        source: std::io::Error,
    },
    /// The extension is not one of `.gltf`, `.glb`, `.obj`, `.ply`.
    #[error("{}: unsupported file type (expected .gltf, .glb, .obj or .ply)", .file.display())]
    UnsupportedFormat { file: PathBuf },
    /// Malformed content.
    #[error("{}: {element}: {message}", .file.display())]
    Parse {
        file: PathBuf,
        element: String,
        message: String,
    },
    /// An index that points past the end of the array it refers to (or is negative).
    #[error("{}: {element}: {what} index {index} out of range ({count} {})", .file.display(), plural(.what))]
    IndexOutOfRange {
        file: PathBuf,
        element: String,
        /// `"vertex"`, `"texture coordinate"` or `"normal"`.
        what: &'static str,
        index: i64,
        count: usize,
    },
    /// A NaN or infinite coordinate.
    #[error("{}: {element}: non-finite coordinate {value}", .file.display())]
    NonFinite {
        file: PathBuf,
        element: String,
        value: String,
    },
    /// Nothing to voxelise.
    #[error("{}: {element}: no triangles{detail}", .file.display())]
    Empty {
        file: PathBuf,
        element: String,
        detail: String,
    },
    /// A referenced file (MTL, texture, buffer, image) is missing or cannot be read.
    #[error("{}: {element}: cannot read '{}': {message}", .file.display(), .path.display())]
    MissingReference {
        file: PathBuf,
        element: String,
        path: PathBuf,
        message: String,
    },
    /// A texture that exists but cannot be decoded.
    #[error("{}: {element}: cannot decode texture '{name}': {message}", .file.display())]
    Texture {
        file: PathBuf,
        element: String,
        name: String,
        message: String,
    },
}

fn plural(what: &str) -> String {
    match what {
        "vertex" => "vertices".to_string(),
        other => format!("{other}s"),
    }
}

/// Loads a mesh, dispatching on the extension: `.gltf`/`.glb`, `.obj`, `.ply`.
///
/// The loaders are written not to panic on any input; as a last line of defence against panics
/// inside the third-party parsers, a panic during loading is caught and returned as a
/// [`MeshError::Parse`] (the panic message is still printed by the panic hook).
pub fn load(path: &Path, opts: &LoadOptions) -> Result<Mesh, MeshError> {
    std::panic::catch_unwind(|| load_unguarded(path, opts))
        .unwrap_or_else(|panic| Err(panic_error(path, panic)))
}

/// [`load`] of a file's content already in memory: `path` picks the reader by its extension,
/// names the file in errors and is the base that referenced files (MTL, textures, buffers) are
/// resolved against. Panics are caught as in [`load`].
pub fn load_bytes(path: &Path, bytes: &[u8], opts: &LoadOptions) -> Result<Mesh, MeshError> {
    std::panic::catch_unwind(|| match extension(path).as_deref() {
        Some("gltf") | Some("glb") => gltf::load_bytes(path, bytes, opts),
        Some("obj") => obj::load_bytes(path, bytes, opts),
        Some("ply") => ply::load_bytes(path, bytes, opts),
        _ => Err(MeshError::UnsupportedFormat {
            file: path.to_path_buf(),
        }),
    })
    .unwrap_or_else(|panic| Err(panic_error(path, panic)))
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

fn panic_error(path: &Path, panic: Box<dyn std::any::Any + Send>) -> MeshError {
    let what = panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_default();
    MeshError::Parse {
        file: path.to_path_buf(),
        element: "file".into(),
        message: format!("malformed input made the parser panic: {what}"),
    }
}

fn load_unguarded(path: &Path, opts: &LoadOptions) -> Result<Mesh, MeshError> {
    match extension(path).as_deref() {
        Some("gltf") | Some("glb") => gltf::load(path, opts),
        Some("obj") => obj::load(path, opts),
        Some("ply") => ply::load(path, opts),
        _ => Err(MeshError::UnsupportedFormat {
            file: path.to_path_buf(),
        }),
    }
}

impl Mesh {
    /// The point the builder and the triangle baseline subtract from every position (in f64)
    /// before anything else: the minimum corner of the bounds, or zero for a mesh whose bounds
    /// lie within [`ORIGIN_NEAR`] extents of the world origin (there the subtraction gains
    /// nothing, and without it such meshes build exactly as they always have).
    pub fn origin(&self) -> DVec3 {
        origin_of(self.bounds)
    }

    /// `true` when the vertex colours are not all the same.
    pub fn vertex_colors_vary(&self) -> bool {
        self.colors.as_ref().is_some_and(|c| {
            let first = c.first().copied().unwrap_or(Vec4::ONE);
            c.iter().any(|v| !v.abs_diff_eq(first, 1e-6))
        })
    }

    /// `false` when all materials used by triangles share one RGBA colour and none of them has
    /// a texture (the builder can then skip per-voxel colours).
    pub fn has_color_variation(&self) -> bool {
        if self.vertex_colors_vary() {
            return true;
        }
        let mut used = vec![false; self.materials.len()];
        for t in &self.triangles {
            if let Some(u) = used.get_mut(t.material as usize) {
                *u = true;
            }
        }
        let mut first: Option<Vec4> = None;
        for (m, _) in self.materials.iter().zip(&used).filter(|(_, &u)| u) {
            if m.texture.is_some() || m.alpha_texture.is_some() {
                return true;
            }
            match first {
                None => first = Some(m.base_color),
                Some(c) if !c.abs_diff_eq(m.base_color, 1e-6) => return true,
                Some(_) => {}
            }
        }
        false
    }

    /// Colour of a surface point: base colour factor × texture sample (trilinear, mip level
    /// chosen from `uv_footprint`, the UV-space extent of the sampled area), alpha included
    /// (multiplied by the alpha texture's alpha when there is one), in linear RGBA 0..1.
    /// An out-of-range material index gives opaque white.
    pub fn sample_color(&self, material: u32, uv: Vec2, uv_footprint: f32) -> Vec4 {
        let Some(m) = self.materials.get(material as usize) else {
            return Vec4::ONE;
        };
        let mut c = m.base_color;
        if let Some(t) = m.texture.and_then(|i| self.textures.get(i as usize)) {
            c *= t.sample(uv, uv_footprint);
        }
        if let Some(t) = m.alpha_texture.and_then(|i| self.textures.get(i as usize)) {
            c.w *= t.sample(uv, uv_footprint).w;
        }
        c
    }
}

/// `v` normalised, `+Z` when it is zero or not finite. Vectors whose squared length is
/// outside f32's comfortable range (it underflows to a subnormal or overflows) are scaled by
/// their largest component first, so the result is always unit length.
fn unit_or_z(v: Vec3) -> Vec3 {
    let l2 = v.length_squared();
    if l2 > 1e-30 && l2 < 1e30 {
        return v.normalize_or(Vec3::Z);
    }
    let m = v.abs().max_element();
    if m > 0.0 && m.is_finite() {
        (v / m).normalize_or(Vec3::Z)
    } else {
        Vec3::Z
    }
}

/// A mesh whose bounds' corners are all within this many extents (its largest side) of the
/// world origin keeps the origin at zero (see [`Mesh::origin`]).
pub const ORIGIN_NEAR: f64 = 16.0;

/// [`Mesh::origin`] of a mesh with bounds `(lo, hi)`.
pub fn origin_of((lo, hi): (DVec3, DVec3)) -> DVec3 {
    let extent = (hi - lo).max_element();
    let far = lo.abs().max(hi.abs()).max_element();
    if far <= ORIGIN_NEAR * extent {
        DVec3::ZERO
    } else {
        lo
    }
}

/// Self-intersecting or degenerate polygons warned about one by one; more are counted.
const MAX_POLYGON_WARNINGS: usize = 20;

/// Accumulates loader output; [`MeshBuilder::finish`] validates it and computes what is missing.
pub(crate) struct MeshBuilder {
    pub file: PathBuf,
    pub positions: Vec<DVec3>,
    /// `Vec3::ZERO` (or anything non-finite) means "no normal given".
    pub normals: Vec<Vec3>,
    pub uvs: Vec<Vec2>,
    /// Linear RGBA vertex colours; empty when the file has none, else one per vertex.
    pub colors: Vec<Vec4>,
    pub triangles: Vec<Triangle>,
    pub materials: Vec<Material>,
    pub textures: Vec<Texture>,
    pub report: LoadReport,
    default_material: Option<u32>,
    /// Scratch for [`MeshBuilder::push_polygon`].
    polygon: Vec<[u32; 3]>,
}

impl MeshBuilder {
    pub fn new(file: &Path) -> Self {
        MeshBuilder {
            file: file.to_path_buf(),
            positions: Vec::new(),
            normals: Vec::new(),
            uvs: Vec::new(),
            colors: Vec::new(),
            triangles: Vec::new(),
            materials: Vec::new(),
            textures: Vec::new(),
            report: LoadReport::default(),
            default_material: None,
            polygon: Vec::new(),
        }
    }

    pub fn warn(&mut self, msg: impl Into<String>) {
        self.report.warnings.push(msg.into());
    }

    /// Index of a white default material, appended on first use.
    pub fn default_material(&mut self) -> u32 {
        if let Some(i) = self.default_material {
            return i;
        }
        let i = self.materials.len() as u32;
        self.materials.push(Material::default());
        self.default_material = Some(i);
        i
    }

    /// Triangulates face `face` (vertex indices `idx`, all in range, at least three; see
    /// [`polygon`]) with material `material`, counting what was done in the report.
    pub fn push_polygon(&mut self, idx: &[u32], material: u32, face: &str) {
        let mut tris = std::mem::take(&mut self.polygon);
        tris.clear();
        // A corner repeated in a row (quads that are triangles, closing vertex repeated)
        // is one corner.
        let mut corners = idx.to_vec();
        corners.dedup();
        while corners.len() > 1 && corners.first() == corners.last() {
            corners.pop();
        }
        let outcome = if corners.len() < 3 {
            // Degenerate: the fan's triangles are dropped and counted by finish().
            for k in 1..idx.len() - 1 {
                tris.push([idx[0], idx[k], idx[k + 1]]);
            }
            polygon::Outcome::Triangle
        } else {
            polygon::triangulate(&self.positions, &corners, &mut tris)
        };
        match outcome {
            polygon::Outcome::Triangle => {}
            polygon::Outcome::Convex => self.report.polygons_triangulated += 1,
            polygon::Outcome::Exact => {
                self.report.polygons_triangulated += 1;
                self.report.polygons_nonconvex += 1;
            }
            polygon::Outcome::Fallback(why) => {
                self.report.polygons_triangulated += 1;
                self.report.polygons_fallback += 1;
                // One warning per face up to a limit, then a count in finish().
                if self.report.polygons_fallback <= MAX_POLYGON_WARNINGS {
                    let msg = format!(
                        "{}: {face}: {} vertices, {why}: triangulated as a fan from its first \
                         vertex, which may cover area outside the polygon",
                        self.file.display(),
                        idx.len()
                    );
                    self.warn(msg);
                }
            }
        }
        self.triangles
            .extend(tris.iter().map(|&v| Triangle { v, material }));
        self.polygon = tris;
    }

    pub fn push_vertex(&mut self, p: DVec3, n: Vec3, uv: Vec2) -> u32 {
        let i = self.positions.len() as u32;
        self.positions.push(p);
        self.normals.push(n);
        self.uvs.push(uv);
        i
    }

    /// Validates everything, drops degenerate triangles, fills in missing normals and computes
    /// the bounds.
    pub fn finish(mut self) -> Result<Mesh, MeshError> {
        let n = self.positions.len();
        if n > u32::MAX as usize {
            return Err(MeshError::Parse {
                file: self.file,
                element: "mesh".into(),
                message: format!("{n} vertices exceed the supported maximum of 2^32 - 1"),
            });
        }
        self.normals.resize(n, Vec3::ZERO);
        self.uvs.resize(n, Vec2::ZERO);
        if !self.colors.is_empty() {
            self.colors.resize(n, Vec4::ONE);
        }
        if self.report.polygons_fallback > MAX_POLYGON_WARNINGS {
            let more = self.report.polygons_fallback - MAX_POLYGON_WARNINGS;
            self.warn(format!(
                "{}: {more} more self-intersecting or degenerate polygons triangulated as fans",
                self.file.display()
            ));
        }
        if self.materials.is_empty() {
            self.default_material();
        }
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            let p = self.positions[i];
            return Err(MeshError::NonFinite {
                file: self.file,
                element: format!("vertex {i}"),
                value: format!("({}, {}, {})", p.x, p.y, p.z),
            });
        }
        let material_count = self.materials.len() as u32;
        let mut bad_material = false;
        // The kept triangles are compacted in place (no second triangle list).
        let mut kept = std::mem::take(&mut self.triangles);
        let mut count = 0usize;
        let mut degenerate = 0usize;
        for i in 0..kept.len() {
            let t = &kept[i];
            for &k in &t.v {
                if k as usize >= n {
                    return Err(MeshError::IndexOutOfRange {
                        file: self.file,
                        element: format!("triangle {i}"),
                        what: "vertex",
                        index: k as i64,
                        count: n,
                    });
                }
            }
            let [a, b, c] = t.v;
            let degenerate_here = a == b || b == c || a == c || {
                let pa = self.positions[a as usize];
                let pb = self.positions[b as usize];
                let pc = self.positions[c as usize];
                (pb - pa).cross(pc - pa) == DVec3::ZERO
            };
            if degenerate_here {
                degenerate += 1;
                continue;
            }
            let mut t = *t;
            if t.material >= material_count {
                bad_material = true;
                t.material = u32::MAX;
            }
            kept[count] = t;
            count += 1;
        }
        kept.truncate(count);
        if bad_material {
            let d = self.default_material();
            for t in kept.iter_mut().filter(|t| t.material == u32::MAX) {
                t.material = d;
            }
            self.warn("some triangles referenced a missing material; the default one is used");
        }
        self.report.degenerate_skipped += degenerate;
        if kept.is_empty() {
            let detail = if self.report.degenerate_skipped > 0 {
                format!(
                    " (all {} triangles are degenerate)",
                    self.report.degenerate_skipped
                )
            } else {
                String::new()
            };
            return Err(MeshError::Empty {
                file: self.file,
                element: "mesh".into(),
                detail,
            });
        }

        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for t in &kept {
            for &k in &t.v {
                let p = self.positions[k as usize];
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        let origin = origin_of((lo, hi));
        // Normals: keep the given ones (normalised), compute the missing ones.
        let missing: Vec<bool> = self
            .normals
            .iter()
            .map(|v| !(v.is_finite() && v.length_squared() > 1e-30))
            .collect();
        if missing.iter().any(|&m| m) {
            let mut acc = vec![Vec3::ZERO; n];
            for t in &kept {
                let [a, b, c] = t.v.map(|k| k as usize);
                // In f32 relative to the origin: for meshes at the origin with f32 input this
                // is exactly the f32 arithmetic the normals have always come from.
                let rel = |k: usize| (self.positions[k] - origin).as_vec3();
                let (pa, pb, pc) = (rel(a), rel(b), rel(c));
                let face = (pb - pa).cross(pc - pa);
                if face.is_finite() {
                    for k in [a, b, c] {
                        if missing[k] {
                            acc[k] += face;
                        }
                    }
                }
            }
            for k in 0..n {
                if missing[k] {
                    self.normals[k] = unit_or_z(acc[k]);
                }
            }
        }
        for (v, m) in self.normals.iter_mut().zip(&missing) {
            if !m {
                *v = unit_or_z(*v);
            }
        }
        let bad_uvs = self.uvs.iter().filter(|uv| !uv.is_finite()).count();
        if bad_uvs > 0 {
            for uv in self.uvs.iter_mut().filter(|uv| !uv.is_finite()) {
                *uv = Vec2::ZERO;
            }
            self.warn(format!(
                "{bad_uvs} vertices had non-finite texture coordinates; set to (0, 0)"
            ));
        }

        let bad_colors = self.colors.iter().filter(|c| !c.is_finite()).count();
        if bad_colors > 0 {
            for c in self.colors.iter_mut().filter(|c| !c.is_finite()) {
                *c = Vec4::ONE;
            }
            self.warn(format!(
                "{bad_colors} vertices had non-finite colours; set to white"
            ));
        }
        self.report.offset_removed = origin.to_array();
        self.report.vertex_colors = !self.colors.is_empty();
        Ok(Mesh {
            positions: self.positions,
            normals: self.normals,
            uvs: self.uvs,
            colors: (!self.colors.is_empty()).then_some(self.colors),
            triangles: kept,
            materials: self.materials,
            textures: self.textures,
            bounds: (lo, hi),
            report: self.report,
        })
    }
}
