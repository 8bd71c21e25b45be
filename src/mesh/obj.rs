//! Wavefront OBJ (geometry through `tobj`) and MTL (own parser).
//!
//! `tobj` runs in multi-index mode with positions in f64 and without triangulation: faces with
//! more than three vertices are triangulated exactly by [`super::polygon`] (convex ones as a
//! fan from the first vertex, as before; non-convex ones by constrained Delaunay
//! triangulation); points and two-vertex lines are ignored. We then build one vertex per distinct
//! (position, texcoord, normal) triple. When `tobj` rejects the file, a second, diagnostic pass
//! over the text finds the offending line so the error can name it. The file is read as lossy
//! UTF-8, so Latin-1 comments and names do not make the load fail.

use glam::{DVec3, Vec2, Vec3, Vec4};
use rayon::prelude::*;
use std::cell::RefCell;
use std::collections::HashMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use super::texture::{decode_texture, TexKind, Texture};
use super::util::{parent_dir, read_file, resolve_reference};
use super::{AlphaMode, LoadOptions, Material, Mesh, MeshBuilder, MeshError, Triangle, Wrap};

/// A texture reference in an MTL statement.
#[derive(Clone, Debug)]
struct MapRef {
    file: String,
    clamp: bool,
    line: usize,
}

#[derive(Clone, Debug)]
struct MtlMaterial {
    name: String,
    kd: Option<[f32; 3]>,
    d: Option<f32>,
    tr: Option<f32>,
    map_kd: Option<MapRef>,
    map_d: Option<MapRef>,
    /// The MTL file (textures are resolved relative to its directory) and the `newmtl` line.
    mtl_file: PathBuf,
    line: usize,
}

#[derive(Default)]
struct MtlState {
    materials: Vec<MtlMaterial>,
    warnings: Vec<String>,
    error: Option<MeshError>,
}

pub(crate) fn load(path: &Path, opts: &LoadOptions) -> Result<Mesh, MeshError> {
    load_bytes(path, &read_file(path)?, opts)
}

pub(crate) fn load_bytes(path: &Path, bytes: &[u8], opts: &LoadOptions) -> Result<Mesh, MeshError> {
    let text = String::from_utf8_lossy(bytes);
    let dir = parent_dir(path);
    let mut usemtl = Vec::new();
    if let Some(e) = scan(path, &text, false, Some(&mut usemtl)) {
        return Err(e);
    }
    let state = RefCell::new(MtlState::default());
    // The struct update keeps this compiling when tobj's optional features add fields.
    #[allow(clippy::needless_update)]
    let tobj_opts = tobj::LoadOptions {
        // Polygons are triangulated by MeshBuilder::push_polygon (exactly, see polygon.rs).
        triangulate: false,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    let loaded = tobj::load_obj_buf(&mut Cursor::new(text.as_bytes()), &tobj_opts, |p| {
        load_mtllib(path, &dir, p, opts, &state)
    });
    let state = state.into_inner();
    if let Some(e) = state.error {
        return Err(e);
    }
    let (models, _) = loaded.map_err(|e| diagnose(path, &text, e))?;

    let mut b = MeshBuilder::new(path);
    b.report.warnings.extend(state.warnings);
    add_materials(&mut b, &state.materials, opts)?;
    let material_count = state.materials.len();
    for name in usemtl {
        if !state.materials.iter().any(|m| m.name == name) {
            b.warn(format!(
                "{}: usemtl '{name}' names no loaded material; its faces use white",
                path.display()
            ));
        }
    }

    // Each model is dropped once copied, so its f64 positions are not held twice for long.
    for model in models {
        let m = &model.mesh;
        if m.positions.iter().any(|v| !v.is_finite()) {
            return Err(diagnose_nonfinite(path, &text));
        }
        let material = match m.material_id {
            Some(id) if id < material_count => id as u32,
            _ => b.default_material(),
        };
        let np = m.positions.len() / 3;
        let pos = |i: u32| -> DVec3 {
            let i = i as usize * 3;
            match m.positions.get(i..i + 3) {
                Some(p) => DVec3::new(p[0], p[1], p[2]),
                None => DVec3::NAN, // cannot happen with tobj's output; rejected by finish()
            }
        };
        let has_uv = !m.texcoords.is_empty() && m.texcoord_indices.len() == m.indices.len();
        let has_n = !m.normals.is_empty() && m.normal_indices.len() == m.indices.len();
        // Corner c of the model -> builder vertex.
        let mut corner = Vec::with_capacity(m.indices.len());
        if !has_uv && !has_n {
            let base = b.positions.len() as u32;
            for i in 0..np as u32 {
                b.push_vertex(pos(i), Vec3::ZERO, Vec2::ZERO);
            }
            corner.extend(m.indices.iter().map(|&i| base + i));
        } else {
            let mut map: HashMap<(u32, u32, u32), u32> = HashMap::with_capacity(m.indices.len());
            for (c, &vi) in m.indices.iter().enumerate() {
                let ti = if has_uv {
                    m.texcoord_indices[c]
                } else {
                    u32::MAX
                };
                let ni = if has_n { m.normal_indices[c] } else { u32::MAX };
                let idx = *map.entry((vi, ti, ni)).or_insert_with(|| {
                    let uv = m
                        .texcoords
                        .get(ti as usize * 2..ti as usize * 2 + 2)
                        .map_or(Vec2::ZERO, |t| Vec2::new(t[0] as f32, 1.0 - t[1] as f32));
                    let n = m
                        .normals
                        .get(ni as usize * 3..ni as usize * 3 + 3)
                        .map_or(Vec3::ZERO, |n| {
                            Vec3::new(n[0] as f32, n[1] as f32, n[2] as f32)
                        });
                    b.push_vertex(pos(vi), n, uv)
                });
                corner.push(idx);
            }
        }
        // Faces: tobj leaves face_arities empty when every face is a triangle.
        if m.face_arities.is_empty() {
            for t in corner.chunks_exact(3) {
                b.triangles.push(Triangle {
                    v: [t[0], t[1], t[2]],
                    material,
                });
            }
        } else {
            let mut start = 0usize;
            for (f, &arity) in m.face_arities.iter().enumerate() {
                let end = start + arity as usize;
                let Some(face) = corner.get(start..end) else {
                    break; // cannot happen with tobj's output
                };
                start = end;
                if face.len() >= 3 {
                    b.push_polygon(face, material, &format!("'{}' face {}", model.name, f + 1));
                }
            }
        }
    }
    b.finish()
}

/// tobj's material loader callback: resolves, reads and parses one `mtllib` argument.
fn load_mtllib(
    obj: &Path,
    dir: &Path,
    requested: &Path,
    opts: &LoadOptions,
    state: &RefCell<MtlState>,
) -> tobj::MTLLoadResult {
    let raw = requested.to_string_lossy().to_string();
    let mut st = state.borrow_mut();
    // `mtllib a.mtl b.mtl` reaches us as one name; split it when the whole does not exist.
    let names: Vec<String> = match resolve_reference(dir, &raw) {
        Ok(_) => vec![raw.clone()],
        Err(_) if raw.split_whitespace().count() > 1 => {
            raw.split_whitespace().map(str::to_string).collect()
        }
        Err(_) => vec![raw.clone()],
    };
    let mut result: tobj::MTLLoadResult = Ok((Vec::new(), Default::default()));
    let mut loaded_any = false;
    for name in names {
        let read = match resolve_reference(dir, &name) {
            Ok(p) => std::fs::read(&p)
                .map(|b| (p.clone(), b))
                .map_err(|e| (p, e.to_string())),
            Err(p) => Err((p, "file not found".to_string())),
        };
        match read {
            Ok((mtl_path, bytes)) => {
                let text = String::from_utf8_lossy(&bytes);
                let parsed = parse_mtl(&text, &mtl_path, &mut st.warnings);
                if let Ok((mats, map)) = &mut result {
                    for m in parsed {
                        map.insert(m.name.clone(), mats.len());
                        mats.push(tobj::Material {
                            name: m.name.clone(),
                            ..Default::default()
                        });
                        st.materials.push(m);
                    }
                }
                loaded_any = true;
            }
            Err((p, msg)) => {
                if opts.strict {
                    if st.error.is_none() {
                        st.error = Some(MeshError::MissingReference {
                            file: obj.to_path_buf(),
                            element: format!("mtllib '{name}'"),
                            path: p,
                            message: msg,
                        });
                    }
                } else {
                    st.warnings.push(format!(
                        "{}: mtllib '{}': cannot read {} ({}); materials default to white",
                        obj.display(),
                        name,
                        p.display(),
                        msg
                    ));
                }
            }
        }
    }
    if loaded_any {
        result
    } else {
        Err(tobj::LoadError::OpenFileFailed)
    }
}

/// Parses MTL text. Unknown statements are ignored; malformed values become warnings.
fn parse_mtl(text: &str, file: &Path, warnings: &mut Vec<String>) -> Vec<MtlMaterial> {
    let mut out: Vec<MtlMaterial> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (key, rest) = match line.split_once(|c: char| c.is_whitespace()) {
            Some((k, r)) => (k, r.trim()),
            None => (line, ""),
        };
        let key = key.to_ascii_lowercase();
        let warn = |warnings: &mut Vec<String>, what: &str| {
            warnings.push(format!("{}: line {line_no}: {what}", file.display()));
        };
        if key == "newmtl" {
            out.push(MtlMaterial {
                name: if rest.is_empty() {
                    "unnamed".to_string()
                } else {
                    rest.to_string()
                },
                kd: None,
                d: None,
                tr: None,
                map_kd: None,
                map_d: None,
                mtl_file: file.to_path_buf(),
                line: line_no,
            });
            continue;
        }
        let Some(cur) = out.last_mut() else {
            continue; // statements before the first newmtl
        };
        match key.as_str() {
            "kd" => {
                let vals: Vec<f32> = rest
                    .split_whitespace()
                    .map_while(|t| t.parse::<f32>().ok())
                    .take(3)
                    .collect();
                match vals.len() {
                    3 => cur.kd = Some([vals[0], vals[1], vals[2]]),
                    1 => cur.kd = Some([vals[0]; 3]),
                    _ => warn(warnings, &format!("cannot parse 'Kd {rest}'; ignored")),
                }
            }
            "d" => {
                match rest
                    .split_whitespace()
                    .find(|t| *t != "-halo")
                    .and_then(|t| t.parse::<f32>().ok())
                {
                    Some(v) => cur.d = Some(v),
                    None => warn(warnings, &format!("cannot parse 'd {rest}'; ignored")),
                }
            }
            "tr" => match rest.split_whitespace().next().and_then(|t| t.parse().ok()) {
                Some(v) => cur.tr = Some(v),
                None => warn(warnings, &format!("cannot parse 'Tr {rest}'; ignored")),
            },
            "map_kd" | "map_d" => match parse_map(rest, line_no) {
                Some(m) if key == "map_kd" => cur.map_kd = Some(m),
                Some(m) => cur.map_d = Some(m),
                None => warn(warnings, &format!("'{key}' without a file name; ignored")),
            },
            _ => {}
        }
    }
    out
}

/// Parses `map_* [options] file name`: `-clamp on` is honoured, other options are skipped.
fn parse_map(rest: &str, line: usize) -> Option<MapRef> {
    let toks: Vec<&str> = rest.split_whitespace().collect();
    let mut i = 0;
    let mut clamp = false;
    while i < toks.len() && toks[i].starts_with('-') && toks[i].len() > 1 {
        let opt = toks[i].to_ascii_lowercase();
        i += 1;
        let is_num = |t: &&str| t.parse::<f32>().is_ok();
        match opt.as_str() {
            "-clamp" => {
                clamp = toks.get(i).is_some_and(|t| t.eq_ignore_ascii_case("on"));
                i += 1;
            }
            "-blendu" | "-blendv" | "-bm" | "-boost" | "-cc" | "-imfchan" | "-texres" | "-type" => {
                i += 1
            }
            "-mm" => i += 2,
            "-o" | "-s" | "-t" => {
                let mut k = 0;
                while k < 3 && toks.get(i).is_some_and(is_num) {
                    i += 1;
                    k += 1;
                }
            }
            _ => {}
        }
    }
    let file = toks.get(i..).unwrap_or(&[]).join(" ");
    (!file.is_empty()).then_some(MapRef { file, clamp, line })
}

struct TexRequest {
    path: PathBuf,
    kind: TexKind,
    wrap: Wrap,
}

/// Turns parsed MTL materials into [`Material`]s, loading their textures in parallel.
fn add_materials(
    b: &mut MeshBuilder,
    mats: &[MtlMaterial],
    opts: &LoadOptions,
) -> Result<(), MeshError> {
    let mut requests: Vec<TexRequest> = Vec::new();
    let mut by_key: HashMap<(PathBuf, TexKind, Wrap), usize> = HashMap::new();
    // Per material: request index for map_Kd and for map_d.
    let mut wanted: Vec<[Option<usize>; 2]> = Vec::with_capacity(mats.len());
    for m in mats {
        let mut w = [None, None];
        for (slot, (map, kind, stmt)) in [
            (&m.map_kd, TexKind::Color, "map_Kd"),
            (&m.map_d, TexKind::Alpha, "map_d"),
        ]
        .into_iter()
        .enumerate()
        {
            let Some(map) = map else { continue };
            let dir = parent_dir(&m.mtl_file);
            match resolve_reference(&dir, &map.file) {
                Ok(path) => {
                    let wrap = if map.clamp {
                        Wrap::ClampToEdge
                    } else {
                        Wrap::Repeat
                    };
                    let key = (path.clone(), kind, wrap);
                    let idx = *by_key.entry(key).or_insert_with(|| {
                        requests.push(TexRequest { path, kind, wrap });
                        requests.len() - 1
                    });
                    w[slot] = Some(idx);
                }
                Err(path) => {
                    let element = format!("material '{}' (line {}): {stmt}", m.name, map.line);
                    if opts.strict {
                        return Err(MeshError::MissingReference {
                            file: m.mtl_file.clone(),
                            element,
                            path,
                            message: "file not found".into(),
                        });
                    }
                    b.warn(format!(
                        "{}: {element}: texture '{}' not found (looked for {}); using the material colour",
                        m.mtl_file.display(),
                        map.file,
                        path.display()
                    ));
                }
            }
        }
        wanted.push(w);
    }

    let decoded: Vec<Result<Texture, String>> = requests
        .par_iter()
        .map(|r| {
            let bytes = std::fs::read(&r.path).map_err(|e| e.to_string())?;
            let name = r.path.display().to_string();
            decode_texture(&bytes, &name, r.kind, r.wrap, r.wrap)
        })
        .collect();
    let mut tex_index: Vec<Option<u32>> = Vec::with_capacity(decoded.len());
    let mut failures: Vec<Option<String>> = Vec::with_capacity(decoded.len());
    for d in decoded {
        match d {
            Ok(t) => {
                tex_index.push(Some(b.textures.len() as u32));
                failures.push(None);
                b.textures.push(t);
            }
            Err(e) => {
                tex_index.push(None);
                failures.push(Some(e));
            }
        }
    }

    for (m, w) in mats.iter().zip(&wanted) {
        let mut slots = [None, None];
        for (slot, req) in w.iter().enumerate() {
            let Some(req) = *req else { continue };
            slots[slot] = tex_index[req];
            if let Some(err) = &failures[req] {
                let element = format!("material '{}' (line {})", m.name, m.line);
                let name = requests[req].path.display().to_string();
                if opts.strict {
                    return Err(MeshError::Texture {
                        file: m.mtl_file.clone(),
                        element,
                        name,
                        message: err.clone(),
                    });
                }
                b.warn(format!(
                    "{}: {element}: cannot decode texture {name} ({err}); using the material colour",
                    m.mtl_file.display()
                ));
            }
        }
        let kd = m.kd.unwrap_or([1.0; 3]);
        let alpha = m.d.or(m.tr.map(|t| 1.0 - t)).unwrap_or(1.0).clamp(0.0, 1.0);
        let alpha_mode = if slots[1].is_some() {
            AlphaMode::Mask(0.5)
        } else if alpha < 1.0 {
            AlphaMode::Blend
        } else {
            AlphaMode::Opaque
        };
        b.materials.push(Material {
            name: m.name.clone(),
            base_color: Vec4::new(kd[0], kd[1], kd[2], alpha),
            texture: slots[0],
            alpha_texture: slots[1],
            alpha_mode,
        });
    }
    Ok(())
}

fn parse_err(path: &Path, element: String, message: impl Into<String>) -> MeshError {
    MeshError::Parse {
        file: path.to_path_buf(),
        element,
        message: message.into(),
    }
}

/// Checks the face lines of the file: every index must parse and be in range. With `full`, the
/// `v`/`vt`/`vn` lines are parsed too (only done to explain a tobj error). Returns the first
/// problem found.
///
/// The cheap variant runs before tobj, which does unchecked arithmetic on face indices (and so
/// panics on overflow in debug builds) and gives no position in its errors.
fn scan(
    path: &Path,
    text: &str,
    full: bool,
    mut usemtl: Option<&mut Vec<String>>,
) -> Option<MeshError> {
    let (mut nv, mut nvt, mut nvn, mut nf) = (0usize, 0usize, 0usize, 0usize);
    let floats = |words: std::str::SplitWhitespace, n: usize| {
        let mut k = 0;
        for w in words.take(n) {
            if w.parse::<f32>().is_err() {
                return false;
            }
            k += 1;
        }
        k == n
    };
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        match key {
            "v" => {
                nv += 1;
                if !full {
                    continue;
                }
                let rest: Vec<&str> = words.clone().collect();
                if !floats(words, 3) {
                    return Some(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "cannot parse position (expected 3 numbers)",
                    ));
                }
                if rest.len() == 4 && rest[3].parse::<f32>() == Ok(0.0) {
                    return Some(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "w is zero",
                    ));
                }
                if rest.len() == 5 || rest.len() > 6 {
                    return Some(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "expected x y z [w] or x y z r g b",
                    ));
                }
            }
            "vt" => {
                nvt += 1;
                if full && !floats(words, 2) {
                    return Some(parse_err(
                        path,
                        format!("line {ln}: texture coordinate {nvt}"),
                        "cannot parse (expected u v)",
                    ));
                }
            }
            "vn" => {
                nvn += 1;
                if full && !floats(words, 3) {
                    return Some(parse_err(
                        path,
                        format!("line {ln}: normal {nvn}"),
                        "cannot parse (expected 3 numbers)",
                    ));
                }
            }
            "f" | "l" => {
                if key == "f" {
                    nf += 1;
                }
                let element = || {
                    if key == "f" {
                        format!("line {ln}: face {nf}")
                    } else {
                        format!("line {ln}: line element")
                    }
                };
                let mut corners = 0;
                for corner in words {
                    corners += 1;
                    let mut parts = 0;
                    for (k, part) in corner.split('/').enumerate() {
                        parts += 1;
                        if part.is_empty() {
                            if k == 0 || k > 2 {
                                return Some(parse_err(
                                    path,
                                    element(),
                                    format!("malformed corner '{corner}'"),
                                ));
                            }
                            continue;
                        }
                        let Ok(x) = part.parse::<i64>() else {
                            return Some(parse_err(
                                path,
                                element(),
                                format!("malformed corner '{corner}'"),
                            ));
                        };
                        let (count, what) = match k {
                            0 => (nv, "vertex"),
                            1 => (nvt, "texture coordinate"),
                            _ => (nvn, "normal"),
                        };
                        let resolved = if x < 0 {
                            (count as i64).checked_add(x)
                        } else {
                            Some(x - 1)
                        };
                        if !resolved.is_some_and(|r| r >= 0 && r < count as i64) {
                            return Some(MeshError::IndexOutOfRange {
                                file: path.to_path_buf(),
                                element: element(),
                                what,
                                index: x,
                                count,
                            });
                        }
                    }
                    if parts > 3 {
                        return Some(parse_err(
                            path,
                            element(),
                            format!("malformed corner '{corner}'"),
                        ));
                    }
                }
                if corners == 0 {
                    return Some(parse_err(path, element(), "face without vertices"));
                }
            }
            "usemtl" => {
                let name = line.trim_start()["usemtl".len()..].trim();
                if name.is_empty() {
                    return Some(parse_err(
                        path,
                        format!("line {ln}"),
                        "usemtl without a name",
                    ));
                }
                if let Some(names) = usemtl.as_deref_mut() {
                    if !names.iter().any(|n| n == name) {
                        names.push(name.to_string());
                    }
                }
            }
            _ => {}
        }
    }
    None
}

/// Describes why tobj rejected the file, naming the line when the scan finds it.
fn diagnose(path: &Path, text: &str, err: tobj::LoadError) -> MeshError {
    scan(path, text, true, None)
        .unwrap_or_else(|| parse_err(path, "file".into(), format!("OBJ parse error: {err}")))
}

/// Finds the first `v` line with a non-finite coordinate.
fn diagnose_nonfinite(path: &Path, text: &str) -> MeshError {
    let mut nv = 0;
    for (i, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        if words.next() != Some("v") {
            continue;
        }
        nv += 1;
        let vals: Vec<f32> = words.filter_map(|w| w.parse().ok()).collect();
        let (xyz, w) = (vals.get(..3).unwrap_or(&[]), vals.get(3).copied());
        let scaled: Vec<f32> = match (vals.len(), w) {
            (4, Some(w)) => xyz.iter().map(|v| v / w).collect(),
            _ => xyz.to_vec(),
        };
        if scaled.iter().any(|v| !v.is_finite()) {
            let value = format!(
                "({})",
                line.split_whitespace()
                    .skip(1)
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            return MeshError::NonFinite {
                file: path.to_path_buf(),
                element: format!("line {}: vertex {nv}", i + 1),
                value,
            };
        }
    }
    MeshError::NonFinite {
        file: path.to_path_buf(),
        element: "vertex".into(),
        value: "(after w division)".into(),
    }
}
