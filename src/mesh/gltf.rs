//! glTF 2.0 (`.gltf` and `.glb`) through the `gltf` crate's document model.
//!
//! Buffers and images are fetched and decoded here rather than by `gltf::import`, so that a
//! missing image is a warning (an error with `strict`) instead of failing the load, only the base
//! colour images are decoded, and malformed URIs cannot panic. Accessors are read by our own
//! bounds-checked reader (any component type, normalised or not, byte strides, sparse
//! substitution). Only the base colour texture's `TEXCOORD_n` set is read.

use ::gltf as gl;
use gl::accessor::{DataType, Dimensions};
use gl::mesh::{Mode, Semantic};
use glam::{Affine2, DMat3, DMat4, DVec4, Mat4, Vec2, Vec3, Vec4};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::texture::{decode_texture, TexKind, Texture};
use super::util::{data_uri, parent_dir, percent_decode, read_file, resolve_reference};
use super::{AlphaMode, LoadOptions, Material, Mesh, MeshBuilder, MeshError, Triangle, Wrap};

/// Accessors without a buffer view (all zeros, possibly sparse) may not take more bytes than
/// this many times the size of all buffers (plus a little), so a tiny file cannot make us
/// allocate gigabytes.
const VIEWLESS_BYTES_FACTOR: usize = 4;
/// Node visits (instances) allowed before the hierarchy is considered cyclic or hostile.
const MAX_NODE_VISITS: usize = 1 << 20;
const MAX_DEPTH: usize = 1024;

fn perr(path: &Path, element: impl Into<String>, message: impl Into<String>) -> MeshError {
    MeshError::Parse {
        file: path.to_path_buf(),
        element: element.into(),
        message: message.into(),
    }
}

enum UriError {
    Missing(PathBuf, String),
    Bad(String),
}

/// Reads a buffer or image URI: `data:` URIs, `file:` URIs and relative paths.
fn read_uri(base: &Path, uri: &str) -> Result<(Vec<u8>, Option<PathBuf>), UriError> {
    if let Some(r) = data_uri(uri) {
        return r.map(|b| (b, None)).map_err(UriError::Bad);
    }
    let rel = if let Some(rest) = uri.strip_prefix("file://") {
        rest
    } else if let Some(rest) = uri.strip_prefix("file:") {
        rest
    } else if uri.contains("://") {
        return Err(UriError::Bad(format!("unsupported URI scheme in '{uri}'")));
    } else {
        uri
    };
    let decoded = percent_decode(rel);
    match resolve_reference(base, &decoded) {
        Ok(p) => std::fs::read(&p)
            .map(|b| (b, Some(p.clone())))
            .map_err(|e| UriError::Missing(p, e.to_string())),
        Err(p) => Err(UriError::Missing(p, "file not found".into())),
    }
}

/// Bytes of `count` elements of `elem` bytes starting `offset` bytes into `view`, plus the stride.
fn view_slice<'a>(
    view: &gl::buffer::View,
    offset: usize,
    count: usize,
    elem: usize,
    buffers: &'a [Vec<u8>],
) -> Result<(&'a [u8], usize), String> {
    let buf = buffers
        .get(view.buffer().index())
        .ok_or_else(|| format!("buffer {} does not exist", view.buffer().index()))?;
    let data = view
        .offset()
        .checked_add(view.length())
        .and_then(|end| buf.get(view.offset()..end))
        .ok_or_else(|| {
            format!(
                "buffer view {} (offset {}, length {}) exceeds buffer {} ({} bytes)",
                view.index(),
                view.offset(),
                view.length(),
                view.buffer().index(),
                buf.len()
            )
        })?;
    let stride = view.stride().unwrap_or(elem);
    if stride < elem {
        return Err(format!(
            "buffer view {}: byte stride {stride} is smaller than the element size {elem}",
            view.index()
        ));
    }
    if count == 0 {
        return Ok((&[], stride));
    }
    (count - 1)
        .checked_mul(stride)
        .and_then(|x| x.checked_add(elem))
        .and_then(|x| x.checked_add(offset))
        .and_then(|end| data.get(offset..end))
        .map(|s| (s, stride))
        .ok_or_else(|| {
            format!(
                "{count} elements of {elem} bytes (stride {stride}, offset {offset}) exceed buffer view {} ({} bytes)",
                view.index(),
                view.length()
            )
        })
}

fn component_f32(b: &[u8], dt: DataType, normalized: bool) -> f32 {
    match dt {
        DataType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        DataType::U8 if normalized => b[0] as f32 / 255.0,
        DataType::U8 => b[0] as f32,
        DataType::I8 if normalized => (b[0] as i8 as f32 / 127.0).max(-1.0),
        DataType::I8 => b[0] as i8 as f32,
        DataType::U16 if normalized => u16::from_le_bytes([b[0], b[1]]) as f32 / 65535.0,
        DataType::U16 => u16::from_le_bytes([b[0], b[1]]) as f32,
        DataType::I16 if normalized => {
            (i16::from_le_bytes([b[0], b[1]]) as f32 / 32767.0).max(-1.0)
        }
        DataType::I16 => i16::from_le_bytes([b[0], b[1]]) as f32,
        DataType::U32 if normalized => {
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64 / u32::MAX as f64) as f32
        }
        DataType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
    }
}

fn component_u32(b: &[u8], dt: DataType) -> u32 {
    match dt {
        DataType::U8 | DataType::I8 => b[0] as u32,
        DataType::U16 | DataType::I16 => u16::from_le_bytes([b[0], b[1]]) as u32,
        DataType::U32 | DataType::F32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
    }
}

/// Reads an accessor of `dims` components per element, decoding each component with `decode`.
fn read_accessor<T: Copy + Default>(
    acc: &gl::Accessor,
    buffers: &[Vec<u8>],
    dims: usize,
    decode: impl Fn(&[u8]) -> T,
) -> Result<Vec<T>, String> {
    let found = acc.dimensions().multiplicity();
    if found != dims || matches!(acc.dimensions(), Dimensions::Mat2) {
        return Err(format!(
            "accessor {}: expected {dims} components per element, found {:?}",
            acc.index(),
            acc.dimensions()
        ));
    }
    let cs = acc.data_type().size();
    let elem = cs * dims;
    let count = acc.count();
    let mut out = match acc.view() {
        Some(view) => {
            let (s, stride) = view_slice(&view, acc.offset(), count, elem, buffers)
                .map_err(|e| format!("accessor {}: {e}", acc.index()))?;
            let mut v = Vec::with_capacity(count * dims);
            for i in 0..count {
                let e = &s[i * stride..i * stride + elem];
                for c in 0..dims {
                    v.push(decode(&e[c * cs..]));
                }
            }
            v
        }
        None => {
            let total: usize = buffers.iter().map(Vec::len).sum();
            let limit = total
                .saturating_mul(VIEWLESS_BYTES_FACTOR)
                .saturating_add(4096);
            if count.saturating_mul(elem) > limit {
                return Err(format!(
                    "accessor {}: {count} elements without a buffer view is implausibly large",
                    acc.index()
                ));
            }
            vec![T::default(); count * dims]
        }
    };
    if let Some(sp) = acc.sparse() {
        let n = sp.count();
        let ind = sp.indices();
        let it = ind.index_type();
        let (isz, idt) = match it {
            gl::accessor::sparse::IndexType::U8 => (1, DataType::U8),
            gl::accessor::sparse::IndexType::U16 => (2, DataType::U16),
            gl::accessor::sparse::IndexType::U32 => (4, DataType::U32),
        };
        let (is, istride) = view_slice(&ind.view(), ind.offset(), n, isz, buffers)
            .map_err(|e| format!("accessor {} sparse indices: {e}", acc.index()))?;
        let vals = sp.values();
        let (vs, vstride) = view_slice(&vals.view(), vals.offset(), n, elem, buffers)
            .map_err(|e| format!("accessor {} sparse values: {e}", acc.index()))?;
        for k in 0..n {
            let target = component_u32(&is[k * istride..k * istride + isz], idt) as usize;
            if target >= count {
                return Err(format!(
                    "accessor {}: sparse index {target} out of range ({count} elements)",
                    acc.index()
                ));
            }
            let e = &vs[k * vstride..k * vstride + elem];
            for c in 0..dims {
                out[target * dims + c] = decode(&e[c * cs..]);
            }
        }
    }
    Ok(out)
}

fn read_vec3(acc: &gl::Accessor, buffers: &[Vec<u8>]) -> Result<Vec<Vec3>, String> {
    let (dt, norm) = (acc.data_type(), acc.normalized());
    let flat = read_accessor(acc, buffers, 3, |b| component_f32(b, dt, norm))?;
    Ok(flat
        .chunks_exact(3)
        .map(|c| Vec3::new(c[0], c[1], c[2]))
        .collect())
}

fn read_vec2(acc: &gl::Accessor, buffers: &[Vec<u8>]) -> Result<Vec<Vec2>, String> {
    let (dt, norm) = (acc.data_type(), acc.normalized());
    let flat = read_accessor(acc, buffers, 2, |b| component_f32(b, dt, norm))?;
    Ok(flat
        .chunks_exact(2)
        .map(|c| Vec2::new(c[0], c[1]))
        .collect())
}

/// COLOR_0: VEC3 or VEC4 of floats or normalised unsigned bytes/shorts, as linear RGBA.
fn read_color(acc: &gl::Accessor, buffers: &[Vec<u8>]) -> Result<Vec<Vec4>, String> {
    let (dt, norm) = (acc.data_type(), acc.normalized());
    let dims = match acc.dimensions() {
        Dimensions::Vec3 => 3,
        Dimensions::Vec4 => 4,
        d => {
            return Err(format!(
                "accessor {}: expected VEC3 or VEC4, found {d:?}",
                acc.index()
            ))
        }
    };
    // Integer colours are normalised whether or not the file says so (the spec requires it).
    let norm = norm || dt != DataType::F32;
    let flat = read_accessor(acc, buffers, dims, |b| component_f32(b, dt, norm))?;
    Ok(flat
        .chunks_exact(dims)
        .map(|c| Vec4::new(c[0], c[1], c[2], if dims == 4 { c[3] } else { 1.0 }))
        .collect())
}

fn read_indices(acc: &gl::Accessor, buffers: &[Vec<u8>]) -> Result<Vec<u32>, String> {
    let dt = acc.data_type();
    if !matches!(dt, DataType::U8 | DataType::U16 | DataType::U32) {
        return Err(format!(
            "accessor {}: index component type {dt:?} (expected unsigned integers)",
            acc.index()
        ));
    }
    read_accessor(acc, buffers, 1, |b| component_u32(b, dt))
}

fn wrap_of(m: gl::texture::WrappingMode) -> Wrap {
    match m {
        gl::texture::WrappingMode::ClampToEdge => Wrap::ClampToEdge,
        gl::texture::WrappingMode::MirroredRepeat => Wrap::MirroredRepeat,
        gl::texture::WrappingMode::Repeat => Wrap::Repeat,
    }
}

/// The texture coordinates a material samples its base colour texture with.
#[derive(Clone, Copy)]
struct UvSet {
    /// `TEXCOORD_n`.
    set: u32,
    /// `KHR_texture_transform`, applied to the coordinates as they are read.
    transform: Option<Affine2>,
}

/// A failed image: its label, the missing file if that was the cause, and the message.
type ImageFailure = (String, Option<PathBuf>, String);

struct ImageJob {
    image: usize,
    wrap_s: Wrap,
    wrap_t: Wrap,
}

/// A node's local transform as the file writes it. The `gltf` crate stores node transforms as
/// f32, which cannot place a node 1e7 units from the origin to better than a unit, so they are
/// read again from the JSON text in f64.
#[derive(serde::Deserialize)]
struct RawNode {
    matrix: Option<[f64; 16]>,
    translation: Option<[f64; 3]>,
    rotation: Option<[f64; 4]>,
    scale: Option<[f64; 3]>,
}

#[derive(serde::Deserialize)]
struct RawNodes {
    #[serde(default)]
    nodes: Vec<RawNode>,
}

impl RawNode {
    /// The local matrix: `matrix` when present (column-major), else `T * R * S`. The rotation
    /// quaternion is used as written (glTF requires a unit quaternion), with the same formula
    /// the `gltf` crate uses, so only the precision changes.
    fn matrix(&self) -> DMat4 {
        if let Some(m) = &self.matrix {
            return DMat4::from_cols_array(m);
        }
        let [tx, ty, tz] = self.translation.unwrap_or([0.0; 3]);
        let [x, y, z, w] = self.rotation.unwrap_or([0.0, 0.0, 0.0, 1.0]);
        let [sx, sy, sz] = self.scale.unwrap_or([1.0; 3]);
        let (x2, y2, z2) = (x + x, y + y, z + z);
        let (xx, xy, xz) = (x2 * x, x2 * y, x2 * z);
        let (yy, yz, zz) = (y2 * y, y2 * z, z2 * z);
        let (wx, wy, wz) = (x2 * w, y2 * w, z2 * w);
        DMat4::from_cols(
            DVec4::new(1.0 - yy - zz, xy + wz, xz - wy, 0.0) * sx,
            DVec4::new(xy - wz, 1.0 - xx - zz, yz + wx, 0.0) * sy,
            DVec4::new(xz + wy, yz - wx, 1.0 - xx - yy, 0.0) * sz,
            DVec4::new(tx, ty, tz, 1.0),
        )
    }
}

/// The JSON text of a `.gltf` file or of a GLB's JSON chunk.
fn json_text(bytes: &[u8]) -> Result<std::borrow::Cow<'_, [u8]>, String> {
    if bytes.starts_with(b"glTF") {
        gl::binary::Glb::from_slice(bytes)
            .map(|g| g.json)
            .map_err(|e| e.to_string())
    } else {
        Ok(bytes.into())
    }
}

/// Every node's local transform in f64, read from the JSON text (see [`RawNode`]).
fn node_matrices(path: &Path, bytes: &[u8], nodes: usize) -> Result<Vec<DMat4>, MeshError> {
    let json = json_text(bytes).map_err(|e| perr(path, "document", e))?;
    let raw: RawNodes = serde_json::from_slice(&json)
        .map_err(|e| perr(path, "document: node transforms", e.to_string()))?;
    if raw.nodes.len() != nodes {
        return Err(perr(
            path,
            "document: node transforms",
            format!("{} nodes read, {nodes} expected", raw.nodes.len()),
        ));
    }
    Ok(raw.nodes.iter().map(RawNode::matrix).collect())
}

/// Parses and validates the document. The `gltf` crate's validation indexes the accessor array
/// with the unchecked `POSITION` index, and its GLB reader subtracts the header size from the
/// declared length unchecked, so both are checked here first.
fn parse_document(path: &Path, bytes: &[u8]) -> Result<(gl::Document, Option<Vec<u8>>), MeshError> {
    if bytes.starts_with(b"glTF") {
        let declared = bytes
            .get(8..12)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        match declared {
            Some(len) if len >= 12 => {}
            _ => return Err(perr(path, "GLB header", "truncated or invalid length")),
        }
    }
    let g = gl::Gltf::from_slice_without_validation(bytes)
        .map_err(|e| perr(path, "document", e.to_string()))?;
    let blob = g.blob;
    let mut json = g.document.into_json();
    // Quantised attributes (normalised or plain integers) are handled by our accessor reader;
    // the gltf crate would reject the file as requiring an unsupported extension.
    json.extensions_required
        .retain(|e| e != "KHR_mesh_quantization");
    let accessors = json.accessors.len();
    for (mi, mesh) in json.meshes.iter().enumerate() {
        for (pi, prim) in mesh.primitives.iter().enumerate() {
            let targets = prim.targets.iter().flatten().flat_map(|t| {
                [&t.positions, &t.normals, &t.tangents]
                    .into_iter()
                    .flatten()
                    .map(|i| i.value())
            });
            let bad = prim
                .attributes
                .values()
                .map(|i| i.value())
                .chain(prim.indices.iter().map(|i| i.value()))
                .chain(targets)
                .find(|&i| i >= accessors);
            if let Some(i) = bad {
                return Err(perr(
                    path,
                    format!("mesh {mi} primitive {pi}"),
                    format!("accessor {i} does not exist ({accessors} accessors)"),
                ));
            }
        }
    }
    let doc = gl::Document::from_json(json).map_err(|e| perr(path, "document", e.to_string()))?;
    Ok((doc, blob))
}

pub(crate) fn load(path: &Path, opts: &LoadOptions) -> Result<Mesh, MeshError> {
    let bytes = read_file(path)?;
    let (doc, blob) = parse_document(path, &bytes)?;
    let nodes = node_matrices(path, &bytes, doc.nodes().len())?;
    drop(bytes);
    load_document(path, doc, blob, &nodes, opts)
}

pub(crate) fn load_bytes(path: &Path, bytes: &[u8], opts: &LoadOptions) -> Result<Mesh, MeshError> {
    let (doc, blob) = parse_document(path, bytes)?;
    let nodes = node_matrices(path, bytes, doc.nodes().len())?;
    load_document(path, doc, blob, &nodes, opts)
}

fn load_document(
    path: &Path,
    doc: gl::Document,
    mut blob: Option<Vec<u8>>,
    node_matrix: &[DMat4],
    opts: &LoadOptions,
) -> Result<Mesh, MeshError> {
    let base = parent_dir(path);
    let mut b = MeshBuilder::new(path);

    // Buffers.
    let mut buffers: Vec<Vec<u8>> = Vec::with_capacity(doc.buffers().len());
    for buf in doc.buffers() {
        let element = format!("buffer {}", buf.index());
        let data = match buf.source() {
            gl::buffer::Source::Bin => blob.take().ok_or_else(|| {
                perr(
                    path,
                    &element,
                    "refers to the GLB binary chunk, which is missing",
                )
            })?,
            gl::buffer::Source::Uri(uri) => match read_uri(&base, uri) {
                Ok((d, _)) => d,
                Err(UriError::Missing(p, message)) => {
                    return Err(MeshError::MissingReference {
                        file: path.to_path_buf(),
                        element,
                        path: p,
                        message,
                    })
                }
                Err(UriError::Bad(m)) => return Err(perr(path, element, m)),
            },
        };
        if data.len() < buf.length() {
            return Err(perr(
                path,
                element,
                format!(
                    "has {} bytes, the file declares {}",
                    data.len(),
                    buf.length()
                ),
            ));
        }
        buffers.push(data);
    }

    // Materials and the images they need.
    let mut jobs: Vec<ImageJob> = Vec::new();
    let mut job_of: HashMap<(usize, Wrap, Wrap), usize> = HashMap::new();
    let mut material_job: Vec<Option<usize>> = Vec::new();
    let mut uv_set: Vec<UvSet> = Vec::new();
    for m in doc.materials() {
        let pbr = m.pbr_metallic_roughness();
        let f = pbr.base_color_factor();
        let alpha_mode = match m.alpha_mode() {
            gl::material::AlphaMode::Opaque => AlphaMode::Opaque,
            gl::material::AlphaMode::Mask => AlphaMode::Mask(m.alpha_cutoff().unwrap_or(0.5)),
            gl::material::AlphaMode::Blend => AlphaMode::Blend,
        };
        let mut job = None;
        let mut set = UvSet {
            set: 0,
            transform: None,
        };
        if let Some(info) = pbr.base_color_texture() {
            set.set = info.tex_coord();
            if let Some(t) = info.texture_transform() {
                // KHR_texture_transform: uv' = T * R * S * uv, and texCoord overrides the set.
                let [ox, oy] = t.offset();
                let [sx, sy] = t.scale();
                let (sin, cos) = t.rotation().sin_cos();
                let m = Affine2::from_cols(
                    Vec2::new(cos * sx, -sin * sx),
                    Vec2::new(sin * sy, cos * sy),
                    Vec2::new(ox, oy),
                );
                if m.is_finite() {
                    set.transform = Some(m);
                    b.report.texture_transforms += 1;
                } else {
                    b.warn(format!(
                        "{}: material {}: non-finite KHR_texture_transform ignored",
                        path.display(),
                        b.materials.len()
                    ));
                }
                if let Some(tc) = t.tex_coord() {
                    set.set = tc;
                }
            }
            let tex = info.texture();
            let sampler = tex.sampler();
            let key = (
                tex.source().index(),
                wrap_of(sampler.wrap_s()),
                wrap_of(sampler.wrap_t()),
            );
            job = Some(*job_of.entry(key).or_insert_with(|| {
                jobs.push(ImageJob {
                    image: key.0,
                    wrap_s: key.1,
                    wrap_t: key.2,
                });
                jobs.len() - 1
            }));
        }
        material_job.push(job);
        uv_set.push(set);
        b.materials.push(Material {
            name: m
                .name()
                .map_or_else(|| format!("material {}", b.materials.len()), str::to_string),
            base_color: Vec4::from_array(f),
            texture: None,
            alpha_texture: None,
            alpha_mode,
            height: None,
        });
    }

    // Decode the images in parallel.
    let images: Vec<gl::Image> = doc.images().collect();
    let decoded: Vec<Result<Texture, ImageFailure>> = jobs
        .par_iter()
        .map(|job| {
            let Some(img) = images.get(job.image) else {
                return Err((
                    format!("image {}", job.image),
                    None,
                    "does not exist".to_string(),
                ));
            };
            let label = img.name().map_or_else(
                || format!("image {}", job.image),
                |n| format!("image {} '{n}'", job.image),
            );
            // Read the image's JSON directly: `Image::source()` panics when a buffer view image
            // has no MIME type or an image has neither a URI nor a buffer view.
            let json = &doc.as_json().images[img.index()];
            let view = json.buffer_view.and_then(|v| doc.views().nth(v.value()));
            let (data, name): (std::borrow::Cow<[u8]>, String) = match (view, &json.uri) {
                (Some(view), _) => {
                    let (s, _) = view_slice(&view, 0, view.length(), 1, &buffers)
                        .map_err(|e| (label.clone(), None, e))?;
                    (s.into(), label.clone())
                }
                (None, Some(uri)) => match read_uri(&base, uri) {
                    Ok((d, p)) => {
                        let name = p.map_or_else(|| label.clone(), |p| p.display().to_string());
                        (d.into(), name)
                    }
                    Err(UriError::Missing(p, m)) => return Err((label, Some(p), m)),
                    Err(UriError::Bad(m)) => return Err((label, None, m)),
                },
                (None, None) => {
                    return Err((label, None, "has neither a URI nor a buffer view".into()))
                }
            };
            decode_texture(&data, &name, TexKind::Color, job.wrap_s, job.wrap_t)
                .map_err(|e| (label, None, e))
        })
        .collect();
    let mut job_texture: Vec<Option<u32>> = Vec::with_capacity(decoded.len());
    for d in decoded {
        match d {
            Ok(t) => {
                job_texture.push(Some(b.textures.len() as u32));
                b.textures.push(t);
            }
            Err((label, missing, message)) => {
                if opts.strict {
                    return Err(match missing {
                        Some(p) => MeshError::MissingReference {
                            file: path.to_path_buf(),
                            element: label,
                            path: p,
                            message,
                        },
                        None => MeshError::Texture {
                            file: path.to_path_buf(),
                            element: label.clone(),
                            name: label,
                            message,
                        },
                    });
                }
                let what = missing.map_or_else(String::new, |p| format!(" ({})", p.display()));
                b.warn(format!(
                    "{}: {label}{what}: {message}; materials using it fall back to their base colour",
                    path.display()
                ));
                job_texture.push(None);
            }
        }
    }
    for (m, job) in b.materials.iter_mut().zip(&material_job) {
        m.texture = job.and_then(|j| job_texture[j]);
    }

    // Scene traversal.
    let roots: Vec<gl::Node> = match doc.default_scene().or_else(|| doc.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; doc.nodes().len()];
            for n in doc.nodes() {
                for c in n.children() {
                    is_child[c.index()] = true;
                }
            }
            doc.nodes().filter(|n| !is_child[n.index()]).collect()
        }
    };
    // The hierarchy is composed in f64, so a node far from the origin places its mesh exactly.
    let mut stack: Vec<(gl::Node, DMat4, usize)> = roots
        .into_iter()
        .rev()
        .map(|n| (n, DMat4::IDENTITY, 0))
        .collect();
    let mut visits = 0usize;
    let mut instanced = false;
    while let Some((node, parent, depth)) = stack.pop() {
        visits += 1;
        if visits > MAX_NODE_VISITS || depth > MAX_DEPTH {
            return Err(perr(
                path,
                format!("node {}", node.index()),
                "node hierarchy is cyclic or too large",
            ));
        }
        // `node_matrix` has one entry per node (checked when it is read).
        let local = node_matrix
            .get(node.index())
            .copied()
            .unwrap_or_else(|| Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4());
        let world = parent * local;
        if let Some(mesh) = node.mesh() {
            instanced = true;
            emit_mesh(path, &mesh, &node, world, &buffers, &uv_set, &mut b)?;
        }
        for c in node.children() {
            stack.push((c, world, depth + 1));
        }
    }
    if !instanced && doc.meshes().len() > 0 {
        b.warn(format!(
            "{}: no node instantiates a mesh; loading all meshes untransformed",
            path.display()
        ));
        if let Some(node) = doc.nodes().next() {
            for mesh in doc.meshes() {
                emit_mesh(
                    path,
                    &mesh,
                    &node,
                    DMat4::IDENTITY,
                    &buffers,
                    &uv_set,
                    &mut b,
                )?;
            }
        } else {
            return Err(perr(path, "document", "meshes but no nodes"));
        }
    }
    b.finish()
}

fn emit_mesh(
    path: &Path,
    mesh: &gl::Mesh,
    node: &gl::Node,
    world: DMat4,
    buffers: &[Vec<u8>],
    uv_sets: &[UvSet],
    b: &mut MeshBuilder,
) -> Result<(), MeshError> {
    let m3 = DMat3::from_mat4(world);
    let det = m3.determinant();
    let normal_matrix = if det.abs() > 1e-30 && det.is_finite() {
        m3.inverse().transpose()
    } else {
        m3
    }
    .as_mat3();
    let flip = det < 0.0;
    for prim in mesh.primitives() {
        let element = match mesh.name() {
            Some(n) => format!(
                "node {} mesh {} '{n}' primitive {}",
                node.index(),
                mesh.index(),
                prim.index()
            ),
            None => format!(
                "node {} mesh {} primitive {}",
                node.index(),
                mesh.index(),
                prim.index()
            ),
        };
        let mode = prim.mode();
        if !matches!(
            mode,
            Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
        ) {
            b.warn(format!(
                "{}: {element}: mode {mode:?} is not triangles; skipped",
                path.display()
            ));
            continue;
        }
        let Some(pos_acc) = prim.get(&Semantic::Positions) else {
            b.warn(format!(
                "{}: {element}: no POSITION attribute; skipped",
                path.display()
            ));
            continue;
        };
        let positions = read_vec3(&pos_acc, buffers)
            .map_err(|e| perr(path, format!("{element}: POSITION"), e))?;
        let n = positions.len();
        if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
            let p = positions[i];
            return Err(MeshError::NonFinite {
                file: path.to_path_buf(),
                element: format!("{element}: POSITION {i}"),
                value: format!("({}, {}, {})", p.x, p.y, p.z),
            });
        }
        let mut normals = match prim.get(&Semantic::Normals) {
            Some(a) => Some(
                read_vec3(&a, buffers).map_err(|e| perr(path, format!("{element}: NORMAL"), e))?,
            ),
            None => None,
        };
        if normals.as_ref().is_some_and(|v| v.len() != n) {
            b.warn(format!(
                "{}: {element}: NORMAL count differs from POSITION; normals recomputed",
                path.display()
            ));
            normals = None;
        }
        let material = match prim.material().index() {
            Some(i) => i as u32,
            None => b.default_material(),
        };
        let UvSet { set, transform } = uv_sets.get(material as usize).copied().unwrap_or(UvSet {
            set: 0,
            transform: None,
        });
        let mut uvs = match prim.get(&Semantic::TexCoords(set)) {
            Some(a) => Some(
                read_vec2(&a, buffers)
                    .map_err(|e| perr(path, format!("{element}: TEXCOORD_{set}"), e))?,
            ),
            None => None,
        };
        if uvs.as_ref().is_some_and(|v| v.len() != n) {
            b.warn(format!(
                "{}: {element}: TEXCOORD_{set} count differs from POSITION; ignored",
                path.display()
            ));
            uvs = None;
        }
        if let (Some(uv), Some(m)) = (uvs.as_mut(), transform) {
            for t in uv.iter_mut() {
                *t = m.transform_point2(*t);
            }
        }
        // COLOR_0 (linear RGB or RGBA, float or normalised integers) multiplies the base
        // colour and texture.
        let mut colors = match prim.get(&Semantic::Colors(0)) {
            Some(a) => Some(
                read_color(&a, buffers)
                    .map_err(|e| perr(path, format!("{element}: COLOR_0"), e))?,
            ),
            None => None,
        };
        if colors.as_ref().is_some_and(|v| v.len() != n) {
            b.warn(format!(
                "{}: {element}: COLOR_0 count differs from POSITION; ignored",
                path.display()
            ));
            colors = None;
        }
        if colors.is_some() && b.colors.len() < b.positions.len() {
            // The first primitive with colours: earlier vertices are white.
            b.colors.resize(b.positions.len(), Vec4::ONE);
        }
        let indices: Vec<u32> = match prim.indices() {
            Some(a) => read_indices(&a, buffers)
                .map_err(|e| perr(path, format!("{element}: indices"), e))?,
            None => (0..n as u32).collect(),
        };
        if let Some((k, &i)) = indices.iter().enumerate().find(|(_, &i)| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                file: path.to_path_buf(),
                element: format!("{element}: index {k}"),
                what: "vertex",
                index: i as i64,
                count: n,
            });
        }
        let mut tris: Vec<[u32; 3]> = Vec::new();
        match mode {
            Mode::Triangles => {
                if !indices.len().is_multiple_of(3) {
                    b.warn(format!(
                        "{}: {element}: {} indices is not a multiple of 3; the rest is ignored",
                        path.display(),
                        indices.len()
                    ));
                }
                tris.extend(indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]));
            }
            Mode::TriangleStrip => {
                for i in 0..indices.len().saturating_sub(2) {
                    let (a, b1, c) = (indices[i], indices[i + 1], indices[i + 2]);
                    tris.push(if i % 2 == 0 { [a, b1, c] } else { [a, c, b1] });
                }
            }
            _ => {
                for i in 1..indices.len().saturating_sub(1) {
                    tris.push([indices[i], indices[i + 1], indices[0]]);
                }
            }
        }
        if flip {
            for t in &mut tris {
                t.swap(1, 2);
            }
        }
        // Transformed as they are pushed (here only checked), so the f64 vertex data exists
        // once, in the builder.
        let world_pos = |i: usize| world.transform_point3(positions[i].as_dvec3());
        if let Some(i) = (0..n).find(|&i| !world_pos(i).is_finite()) {
            return Err(MeshError::NonFinite {
                file: path.to_path_buf(),
                element: format!("{element}: POSITION {i} (after the node transform)"),
                value: format!("{}", world_pos(i)),
            });
        }
        if b.positions.len() + 3 * tris.len().max(n) > u32::MAX as usize {
            return Err(perr(path, element, "scene has more than 2^32 vertices"));
        }
        let uv = |i: u32| uvs.as_ref().map_or(Vec2::ZERO, |u| u[i as usize]);
        let color = |i: u32| colors.as_ref().map_or(Vec4::ONE, |c| c[i as usize]);
        let colored = colors.is_some() || !b.colors.is_empty();
        match &normals {
            Some(nrm) => {
                let base = b.positions.len() as u32;
                for (i, &nv) in nrm.iter().enumerate().take(n) {
                    let nn = (normal_matrix * nv).normalize_or_zero();
                    b.push_vertex(world_pos(i), nn, uv(i as u32));
                    if colored {
                        b.colors.push(color(i as u32));
                    }
                }
                b.triangles.extend(tris.iter().map(|t| Triangle {
                    v: [base + t[0], base + t[1], base + t[2]],
                    material,
                }));
            }
            None => {
                // glTF asks for flat normals when NORMAL is absent: give each triangle its own
                // vertices so the builder computes per-face normals.
                for t in &tris {
                    let v = t.map(|i| {
                        if colored {
                            b.colors.push(color(i));
                        }
                        b.push_vertex(world_pos(i as usize), Vec3::ZERO, uv(i))
                    });
                    b.triangles.push(Triangle { v, material });
                }
            }
        }
    }
    Ok(())
}
