//! PLY reader (hand-written): `ascii`, `binary_little_endian` and `binary_big_endian`.
//!
//! * `vertex` element: `x y z` (any numeric type), optional `nx ny nz`, optional texture
//!   coordinates named `u v`, `s t`, `texture_u texture_v` or `texture_s texture_t` (converted to
//!   top-left origin with `v' = 1 - v`). Other properties, list properties included, are skipped.
//! * `face` element: the `vertex_indices` (or `vertex_index`) list, any count and index type;
//!   polygons are fan-triangulated, faces with fewer than 3 vertices are counted as degenerate.
//! * Other elements are skipped. A `comment TextureFile <name>` header line (MeshLab's
//!   convention) becomes the texture of the single material.
//!
//! Every element count is checked against the bytes left in the file before anything is
//! allocated from it; truncated or malformed data is an error naming the element, never a panic.

use glam::{DVec3, Vec2, Vec3, Vec4};
use std::path::Path;

use super::texture::{decode_texture, TexKind};
use super::util::{parent_dir, read_file, resolve_reference};
use super::{LoadOptions, Material, Mesh, MeshBuilder, MeshError, Wrap};
use crate::srgb::decode_f32 as srgb_decode_f;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum PropType {
    Scalar(Scalar),
    List(Scalar, Scalar),
}

#[derive(Clone, Debug)]
struct Prop {
    name: String,
    ty: PropType,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Prop>,
}

impl Element {
    /// Smallest number of bytes one element occupies in a binary file.
    fn min_binary_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.ty {
                PropType::Scalar(s) => s.size(),
                PropType::List(c, _) => c.size(),
            })
            .sum()
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// A source of numbers: binary or ASCII body.
trait Source {
    fn read(&mut self, s: Scalar) -> Result<f64, &'static str>;
    fn remaining(&self) -> usize;
    /// Skips `n` items of type `s` (already checked to be plausible).
    fn skip(&mut self, s: Scalar, n: usize) -> Result<(), &'static str>;
    /// Can `count` elements of `min_size` bytes (binary) fit in what is left?
    fn fits(&self, count: u64, min_binary_size: usize) -> bool;
}

const TRUNCATED: &str = "unexpected end of file (truncated?)";

struct Binary<'a> {
    data: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl Source for Binary<'_> {
    fn read(&mut self, s: Scalar) -> Result<f64, &'static str> {
        let n = s.size();
        let bytes = self.data.get(self.pos..self.pos + n).ok_or(TRUNCATED)?;
        self.pos += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(bytes);
        if self.big_endian {
            a[..n].reverse();
        }
        Ok(match s {
            Scalar::I8 => a[0] as i8 as f64,
            Scalar::U8 => a[0] as f64,
            Scalar::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(a),
        })
    }

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn skip(&mut self, s: Scalar, n: usize) -> Result<(), &'static str> {
        let bytes = n.checked_mul(s.size()).ok_or(TRUNCATED)?;
        if bytes > self.remaining() {
            return Err(TRUNCATED);
        }
        self.pos += bytes;
        Ok(())
    }

    fn fits(&self, count: u64, min_size: usize) -> bool {
        min_size == 0 || count <= (self.remaining() / min_size) as u64
    }
}

struct Ascii<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Ascii<'a> {
    fn token(&mut self) -> Option<&'a [u8]> {
        let d = self.data;
        while self.pos < d.len() && d[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        let start = self.pos;
        while self.pos < d.len() && !d[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
        (self.pos > start).then(|| &d[start..self.pos])
    }
}

impl Source for Ascii<'_> {
    fn read(&mut self, _s: Scalar) -> Result<f64, &'static str> {
        let t = self.token().ok_or(TRUNCATED)?;
        std::str::from_utf8(t)
            .ok()
            .and_then(|t| t.parse::<f64>().ok())
            .ok_or("invalid number")
    }

    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn skip(&mut self, s: Scalar, n: usize) -> Result<(), &'static str> {
        for _ in 0..n {
            self.read(s)?;
        }
        Ok(())
    }

    fn fits(&self, count: u64, min_size: usize) -> bool {
        // Every value needs at least one character and one separator (except the very last).
        min_size == 0 || count <= (self.remaining() / 2 + 1) as u64
    }
}

pub(crate) fn load(path: &Path, opts: &LoadOptions) -> Result<Mesh, MeshError> {
    load_bytes(path, &read_file(path)?, opts)
}

pub(crate) fn load_bytes(path: &Path, data: &[u8], opts: &LoadOptions) -> Result<Mesh, MeshError> {
    let perr = |element: &str, message: String| MeshError::Parse {
        file: path.to_path_buf(),
        element: element.to_string(),
        message,
    };
    let header = parse_header(data).map_err(|(el, msg)| perr(&el, msg))?;
    let mut b = MeshBuilder::new(path);
    let body = &data[header.body_start..];
    match header.format {
        Format::Ascii => {
            let mut src = Ascii { data: body, pos: 0 };
            parse_body(path, &header.elements, &mut src, &mut b)?;
        }
        Format::BinaryLe | Format::BinaryBe => {
            let mut src = Binary {
                data: body,
                pos: 0,
                big_endian: header.format == Format::BinaryBe,
            };
            parse_body(path, &header.elements, &mut src, &mut b)?;
        }
    }

    let mut material = Material::default();
    if let Some(name) = &header.texture_file {
        let element = format!("comment TextureFile '{name}'");
        let loaded = resolve_reference(&parent_dir(path), name)
            .map_err(|p| (p, "file not found".to_string()))
            .and_then(|p| {
                let bytes = std::fs::read(&p).map_err(|e| (p.clone(), e.to_string()))?;
                decode_texture(&bytes, name, TexKind::Color, Wrap::Repeat, Wrap::Repeat)
                    .map_err(|e| (p, e))
            });
        match loaded {
            Ok(t) => {
                material.texture = Some(0);
                material.name = name.clone();
                b.textures.push(t);
            }
            Err((p, msg)) if opts.strict => {
                return Err(MeshError::MissingReference {
                    file: path.to_path_buf(),
                    element,
                    path: p,
                    message: msg,
                });
            }
            Err((p, msg)) => b.warn(format!(
                "{}: {element}: cannot load {} ({msg}); using white",
                path.display(),
                p.display()
            )),
        }
    }
    material.base_color = Vec4::ONE;
    b.materials.push(material);
    b.finish()
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    body_start: usize,
    texture_file: Option<String>,
}

fn parse_header(data: &[u8]) -> Result<Header, (String, String)> {
    let herr = |line: usize, msg: &str| (format!("header line {line}"), msg.to_string());
    if !data.starts_with(b"ply") {
        return Err(("header".into(), "missing 'ply' signature".into()));
    }
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut texture_file = None;
    loop {
        if pos >= data.len() {
            return Err(("header".into(), "no 'end_header' line".into()));
        }
        let end = data[pos..]
            .iter()
            .position(|&c| c == b'\n')
            .map_or(data.len(), |i| pos + i);
        let raw = String::from_utf8_lossy(&data[pos..end]);
        pos = (end + 1).min(data.len());
        line_no += 1;
        let line = raw.trim();
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.first().copied() {
            None => {}
            Some("ply") if line_no == 1 => {}
            Some("format") => {
                format = Some(match words.get(1).copied() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::BinaryLe,
                    Some("binary_big_endian") => Format::BinaryBe,
                    _ => return Err(herr(line_no, "unknown format")),
                });
            }
            Some("comment")
                if words
                    .get(1)
                    .is_some_and(|w| w.eq_ignore_ascii_case("texturefile")) =>
            {
                let name = words[2..].join(" ");
                if !name.is_empty() {
                    texture_file = Some(name);
                }
            }
            Some("comment") | Some("obj_info") => {}
            Some("element") => {
                let (Some(name), Some(count)) = (words.get(1), words.get(2)) else {
                    return Err(herr(line_no, "expected 'element <name> <count>'"));
                };
                let Ok(count) = count.parse::<u64>() else {
                    return Err(herr(line_no, "invalid element count"));
                };
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let Some(el) = elements.last_mut() else {
                    return Err(herr(line_no, "property before any element"));
                };
                let prop = if words.get(1) == Some(&"list") {
                    match (
                        words.get(2).and_then(|w| Scalar::parse(w)),
                        words.get(3).and_then(|w| Scalar::parse(w)),
                        words.get(4),
                    ) {
                        (Some(c), Some(i), Some(name)) => Prop {
                            name: name.to_string(),
                            ty: PropType::List(c, i),
                        },
                        _ => {
                            return Err(herr(
                                line_no,
                                "expected 'property list <type> <type> <name>'",
                            ))
                        }
                    }
                } else {
                    match (words.get(1).and_then(|w| Scalar::parse(w)), words.get(2)) {
                        (Some(t), Some(name)) => Prop {
                            name: name.to_string(),
                            ty: PropType::Scalar(t),
                        },
                        _ => return Err(herr(line_no, "expected 'property <type> <name>'")),
                    }
                };
                el.props.push(prop);
            }
            Some("end_header") => break,
            Some(_) => return Err(herr(line_no, "unknown header keyword")),
        }
    }
    let format = format.ok_or(("header".to_string(), "no 'format' line".to_string()))?;
    Ok(Header {
        format,
        elements,
        body_start: pos,
        texture_file,
    })
}

#[derive(Clone, Copy, PartialEq)]
enum Role {
    X,
    Y,
    Z,
    Nx,
    Ny,
    Nz,
    U,
    V,
    R,
    G,
    B,
    A,
    Skip,
}

fn vertex_role(name: &str) -> Role {
    match name {
        "x" => Role::X,
        "y" => Role::Y,
        "z" => Role::Z,
        "nx" | "normal_x" => Role::Nx,
        "ny" | "normal_y" => Role::Ny,
        "nz" | "normal_z" => Role::Nz,
        "u" | "s" | "texture_u" | "texture_s" => Role::U,
        "v" | "t" | "texture_v" | "texture_t" => Role::V,
        "red" | "diffuse_red" | "r" => Role::R,
        "green" | "diffuse_green" | "g" => Role::G,
        "blue" | "diffuse_blue" | "b" => Role::B,
        "alpha" | "diffuse_alpha" | "a" => Role::A,
        _ => Role::Skip,
    }
}

/// Reads a list count: a non-negative integer.
fn read_count<S: Source>(src: &mut S, s: Scalar) -> Result<usize, &'static str> {
    let c = src.read(s)?;
    if c < 0.0 || c.fract() != 0.0 || !c.is_finite() {
        return Err("invalid list length");
    }
    if c > src.remaining() as f64 {
        return Err(TRUNCATED);
    }
    Ok(c as usize)
}

fn parse_body<S: Source>(
    path: &Path,
    elements: &[Element],
    src: &mut S,
    b: &mut MeshBuilder,
) -> Result<(), MeshError> {
    let perr = |element: String, message: &str| MeshError::Parse {
        file: path.to_path_buf(),
        element,
        message: message.to_string(),
    };
    let vertex_count = elements
        .iter()
        .find(|e| e.name == "vertex")
        .map(|e| e.count)
        .ok_or_else(|| perr("header".into(), "no 'vertex' element"))?;
    let mut seen_vertex = false;
    let mut seen_face = false;
    let mut deferred = Vec::new();
    for el in elements {
        if el.props.is_empty() {
            continue;
        }
        if !src.fits(el.count, el.min_binary_size()) {
            return Err(perr(
                format!("element '{}'", el.name),
                &format!(
                    "{} elements cannot fit in the {} bytes left (truncated file or bad count?)",
                    el.count,
                    src.remaining()
                ),
            ));
        }
        let count = el.count as usize; // fits in memory-sized data, checked above
        if el.name == "vertex" && !seen_vertex {
            seen_vertex = true;
            read_vertices(path, el, count, src, b)?;
        } else if el.name == "face" && !seen_face {
            seen_face = true;
            read_faces(path, el, count, vertex_count, src, b, &mut deferred)?;
        } else {
            for i in 0..count {
                for p in &el.props {
                    let r = match p.ty {
                        PropType::Scalar(s) => src.read(s).map(|_| ()),
                        PropType::List(c, it) => read_count(src, c).and_then(|n| src.skip(it, n)),
                    };
                    r.map_err(|m| perr(format!("{} {i}", el.name), m))?;
                }
            }
        }
    }
    if b.positions.len() as u64 == vertex_count {
        for (f, idx) in deferred {
            b.push_polygon(&idx, 0, &format!("face {f}"));
        }
    }
    if !seen_face {
        b.warn(format!(
            "{}: no 'face' element (point cloud?)",
            path.display()
        ));
    }
    Ok(())
}

fn read_vertices<S: Source>(
    path: &Path,
    el: &Element,
    count: usize,
    src: &mut S,
    b: &mut MeshBuilder,
) -> Result<(), MeshError> {
    let roles: Vec<Role> = el.props.iter().map(|p| vertex_role(&p.name)).collect();
    let has = |r: Role| roles.contains(&r);
    if !(has(Role::X) && has(Role::Y) && has(Role::Z)) {
        return Err(MeshError::Parse {
            file: path.to_path_buf(),
            element: "element 'vertex'".into(),
            message: "missing x, y or z property".into(),
        });
    }
    let has_n = has(Role::Nx) && has(Role::Ny) && has(Role::Nz);
    let has_uv = has(Role::U) && has(Role::V);
    let has_rgb = has(Role::R) && has(Role::G) && has(Role::B);
    // Colour channels are normalised by their type: integers by their maximum, floats as is.
    let scale: [f64; 12] = std::array::from_fn(|k| {
        let role = [Role::R, Role::G, Role::B, Role::A].get(k.wrapping_sub(8));
        let ty = role.and_then(|r| roles.iter().position(|x| x == r));
        match ty.map(|i| el.props[i].ty) {
            Some(PropType::Scalar(Scalar::U8)) => 1.0 / 255.0,
            Some(PropType::Scalar(Scalar::U16)) => 1.0 / 65535.0,
            Some(PropType::Scalar(Scalar::I8)) => 1.0 / 127.0,
            Some(PropType::Scalar(Scalar::I16)) => 1.0 / 32767.0,
            Some(PropType::Scalar(Scalar::U32)) => 1.0 / u32::MAX as f64,
            Some(PropType::Scalar(Scalar::I32)) => 1.0 / i32::MAX as f64,
            _ => 1.0,
        }
    });
    if has(Role::R) && !has_rgb {
        b.warn(format!(
            "{}: vertex colours need red, green and blue; ignored",
            path.display()
        ));
    }
    b.positions.reserve(count);
    b.normals.reserve(count);
    b.uvs.reserve(count);
    if has_rgb {
        b.colors.reserve(count);
    }
    for i in 0..count {
        let mut v = [0f64; 12];
        v[11] = 1.0;
        for (p, role) in el.props.iter().zip(&roles) {
            let r = match p.ty {
                PropType::Scalar(s) => src.read(s).map(|x| {
                    if *role != Role::Skip {
                        v[*role as usize] = x * scale[*role as usize];
                    }
                }),
                PropType::List(c, it) => read_count(src, c).and_then(|n| src.skip(it, n)),
            };
            r.map_err(|m| MeshError::Parse {
                file: path.to_path_buf(),
                element: format!("vertex {i}"),
                message: m.to_string(),
            })?;
        }
        let p = DVec3::new(v[0], v[1], v[2]);
        if !p.is_finite() {
            return Err(MeshError::NonFinite {
                file: path.to_path_buf(),
                element: format!("vertex {i}"),
                value: format!("({}, {}, {})", v[0], v[1], v[2]),
            });
        }
        let n = if has_n {
            Vec3::new(v[3] as f32, v[4] as f32, v[5] as f32)
        } else {
            Vec3::ZERO
        };
        let uv = if has_uv {
            Vec2::new(v[6] as f32, 1.0 - v[7] as f32)
        } else {
            Vec2::ZERO
        };
        b.push_vertex(p, n, uv);
        if has_rgb {
            // Colours are display (sRGB-encoded) values, like texels: decoded to linear.
            let c = |x: f64| srgb_decode_f(x.clamp(0.0, 1.0) as f32);
            b.colors.push(Vec4::new(
                c(v[8]),
                c(v[9]),
                c(v[10]),
                v[11].clamp(0.0, 1.0) as f32,
            ));
        }
    }
    Ok(())
}

fn read_faces<S: Source>(
    path: &Path,
    el: &Element,
    count: usize,
    vertex_count: u64,
    src: &mut S,
    b: &mut MeshBuilder,
    deferred: &mut Vec<(usize, Vec<u32>)>,
) -> Result<(), MeshError> {
    let list = el
        .props
        .iter()
        .position(|p| {
            matches!(p.ty, PropType::List(..))
                && (p.name == "vertex_indices" || p.name == "vertex_index")
        })
        .ok_or_else(|| MeshError::Parse {
            file: path.to_path_buf(),
            element: "element 'face'".into(),
            message: "no 'vertex_indices' list property".into(),
        })?;
    let material = 0u32;
    b.triangles.reserve(count);
    let mut idx: Vec<u32> = Vec::with_capacity(16);
    for f in 0..count {
        let perr = |m: &str| MeshError::Parse {
            file: path.to_path_buf(),
            element: format!("face {f}"),
            message: m.to_string(),
        };
        for (k, p) in el.props.iter().enumerate() {
            match p.ty {
                PropType::Scalar(s) => {
                    src.read(s).map_err(perr)?;
                }
                PropType::List(c, it) => {
                    let n = read_count(src, c).map_err(perr)?;
                    if k != list {
                        src.skip(it, n).map_err(perr)?;
                        continue;
                    }
                    idx.clear();
                    for _ in 0..n {
                        let x = src.read(it).map_err(perr)?;
                        if x.fract() != 0.0 || x < 0.0 || x >= vertex_count as f64 {
                            return Err(MeshError::IndexOutOfRange {
                                file: path.to_path_buf(),
                                element: format!("face {f}"),
                                what: "vertex",
                                index: x as i64,
                                count: vertex_count as usize,
                            });
                        }
                        idx.push(x as u32);
                    }
                }
            }
        }
        if idx.len() < 3 {
            b.report.degenerate_skipped += 1;
            continue;
        }
        if b.positions.len() as u64 >= vertex_count {
            b.push_polygon(&idx, material, &format!("face {f}"));
        } else {
            // Faces before the vertices (legal, rare): triangulated once the vertices are read.
            deferred.push((f, idx.clone()));
        }
    }
    Ok(())
}
