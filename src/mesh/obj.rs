//! Wavefront OBJ and MTL, both parsed here.
//!
//! The geometry is read in two passes over the text (after [`scan`] has checked every face
//! index). The first puts every `v` line straight into the mesh's f64 position array and `vt`/`vn`
//! into f32 arrays; the second reads the faces and builds one vertex per distinct (position,
//! texcoord, normal) triple within a model (faces between `o`/`g` lines and material changes),
//! reusing the position's own slot for the first triple and appending a vertex only for the
//! others. So the reader holds one copy of the positions in f64 (`tobj`, used before, held two,
//! plus a face list several times larger than the vertex data). Faces with more than three
//! vertices are triangulated exactly by [`super::polygon`] (convex ones as a fan from the first
//! vertex, as before; non-convex ones by constrained Delaunay triangulation); points and
//! two-vertex lines are ignored. Errors name the line. The file is read as lossy UTF-8, so
//! Latin-1 comments and names do not make the load fail.

use glam::{DVec3, Vec2, Vec3, Vec4};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::texture::{decode_texture, TexKind, Texture};
use super::util::{parent_dir, read_file, resolve_reference};
use super::{
    AlphaMode, HeightMap, LoadOptions, Material, Mesh, MeshBuilder, MeshError, Triangle, Wrap,
};

/// A texture reference in an MTL statement.
#[derive(Clone, Debug)]
struct MapRef {
    file: String,
    clamp: bool,
    /// `-bm mult` (bump maps; 1 when absent).
    bm: f32,
    /// `-mm base gain` (1 and 0 when absent).
    mm: (f32, f32),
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
    disp: Option<MapRef>,
    /// `bump` or `map_bump` (the last one given).
    bump: Option<MapRef>,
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
    let counts = scan(path, &text, false, Some(&mut usemtl))?;
    if counts.v > u32::MAX as usize {
        return Err(parse_err(
            path,
            "file".into(),
            format!(
                "{} vertices exceed the supported maximum of 2^32 - 1",
                counts.v
            ),
        ));
    }
    let mut b = MeshBuilder::new(path);
    let attrs = read_vertices(path, &text, counts, &mut b)?;
    let mut state = MtlState::default();
    read_faces(path, &text, &dir, opts, &attrs, &mut state, &mut b)?;
    drop(attrs);
    if let Some(e) = state.error {
        return Err(e);
    }
    if b.positions.iter().any(|v| !v.is_finite()) {
        return Err(diagnose_nonfinite(path, &text));
    }

    // Materials are added once all MTL files are read; the polygon warnings that came up while
    // the faces were read follow the material warnings, as they did when tobj read the faces.
    let polygon_warnings = std::mem::take(&mut b.report.warnings);
    b.report.warnings.extend(state.warnings);
    add_materials(&mut b, &state.materials, opts)?;
    for name in usemtl {
        if !state.materials.iter().any(|m| m.name == name) {
            b.warn(format!(
                "{}: usemtl '{name}' names no loaded material; its faces use white",
                path.display()
            ));
        }
    }
    b.report.warnings.extend(polygon_warnings);
    if b.triangles.iter().any(|t| t.material == NO_MATERIAL) {
        let d = b.default_material();
        for t in b.triangles.iter_mut().filter(|t| t.material == NO_MATERIAL) {
            t.material = d;
        }
    }
    b.finish()
}

/// Material of the faces read before any `usemtl` names a loaded material; replaced by the
/// builder's default material once the MTL materials are in place.
const NO_MATERIAL: u32 = u32::MAX;

/// Texture coordinates and normals as the file lists them (f32: they are stored as f32).
struct Attributes {
    vt: Vec<Vec2>,
    vn: Vec<Vec3>,
}

/// First pass: every `v` line straight into the builder's f64 position array (in file order,
/// so vertex `i` of the file is builder vertex `i`), `vt` and `vn` into f32 arrays. The builder
/// holds the only f64 copy of the positions; the second pass ([`read_faces`]) adds vertices only
/// where one position needs several texture coordinates or normals.
fn read_vertices(
    path: &Path,
    text: &str,
    counts: Counts,
    b: &mut MeshBuilder,
) -> Result<Attributes, MeshError> {
    b.positions.reserve_exact(counts.v);
    b.normals.reserve_exact(counts.v);
    b.uvs.reserve_exact(counts.v);
    let mut attrs = Attributes {
        vt: Vec::with_capacity(counts.vt),
        vn: Vec::with_capacity(counts.vn),
    };
    let fail = |line: usize, what: &str| {
        scan(path, text, true, None).err().unwrap_or_else(|| {
            parse_err(path, format!("line {line}"), format!("cannot parse {what}"))
        })
    };
    for (i, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => {
                let p = parse_position(&mut words).ok_or_else(|| fail(i + 1, "the position"))?;
                b.push_vertex(p, Vec3::ZERO, Vec2::ZERO);
            }
            Some("vt") => {
                let [u, v] = parse_floats::<2>(&mut words)
                    .ok_or_else(|| fail(i + 1, "the texture coordinate"))?;
                attrs.vt.push(Vec2::new(u as f32, 1.0 - v as f32));
            }
            Some("vn") => {
                let [x, y, z] =
                    parse_floats::<3>(&mut words).ok_or_else(|| fail(i + 1, "the normal"))?;
                attrs.vn.push(Vec3::new(x as f32, y as f32, z as f32));
            }
            _ => {}
        }
    }
    Ok(attrs)
}

/// The first `N` words as numbers (further words are ignored).
fn parse_floats<const N: usize>(words: &mut std::str::SplitWhitespace) -> Option<[f64; N]> {
    let mut out = [0.0; N];
    for c in &mut out {
        *c = words.next()?.parse().ok()?;
    }
    Some(out)
}

/// `v x y z`, `v x y z w` (divided by `w`, which must not be zero) or `v x y z r g b` (the
/// colour is not used).
fn parse_position(words: &mut std::str::SplitWhitespace) -> Option<DVec3> {
    let p = DVec3::from_array(parse_floats::<3>(words)?);
    let Some(first) = words.next() else {
        return Some(p);
    };
    match (words.next(), words.next()) {
        (None, _) => {
            let w: f64 = first.parse().ok()?;
            (w != 0.0).then(|| p / w)
        }
        (Some(_), None) => None,
        (Some(_), Some(_)) => words.next().is_none().then_some(p),
    }
}

/// Second pass: faces, groups, `mtllib` and `usemtl`, in file order.
///
/// One builder vertex per distinct (position, texture coordinate, normal) triple within a model
/// (a run of faces between `o`/`g` lines and material changes, as tobj split the file): the
/// first triple that uses a position takes the position's own vertex, any other triple gets a
/// new vertex appended with a copy of the position. Positions no face uses are removed at the
/// end, in place.
fn read_faces(
    path: &Path,
    text: &str,
    dir: &Path,
    opts: &LoadOptions,
    attrs: &Attributes,
    state: &mut MtlState,
    b: &mut MeshBuilder,
) -> Result<(), MeshError> {
    let n_raw = b.positions.len();
    // For each position of the file: the (model, texcoord, normal) that owns its vertex.
    const FREE: [u32; 3] = [u32::MAX; 3];
    let mut owner: Vec<[u32; 3]> = vec![FREE; n_raw];
    let mut extra: HashMap<(u32, u32, u32), u32> = HashMap::new();
    let mut mat_map: HashMap<String, usize> = HashMap::new();
    let (mut nv, mut nvt, mut nvn) = (0usize, 0usize, 0usize);
    let mut model = 0u32;
    let mut model_name = String::new();
    let mut model_has_faces = false;
    let mut model_face = 0usize;
    let mut material: Option<usize> = None;
    let mut face: Vec<u32> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        match key {
            "v" => nv += 1,
            "vt" => nvt += 1,
            "vn" => nvn += 1,
            "f" | "l" => {
                model_has_faces = true;
                if key == "l" {
                    continue;
                }
                face.clear();
                for corner in words {
                    let (vi, ti, ni) = resolve_corner(corner, nv, nvt, nvn).ok_or_else(|| {
                        parse_err(
                            path,
                            format!("line {}", i + 1),
                            format!("malformed corner '{corner}'"),
                        )
                    })?;
                    let key = [model, ti, ni];
                    let o = &mut owner[vi as usize];
                    let id = if *o == FREE || *o == key {
                        if *o == FREE {
                            *o = key;
                            if let Some(&n) = attrs.vn.get(ni as usize) {
                                b.normals[vi as usize] = n;
                            }
                            if let Some(&t) = attrs.vt.get(ti as usize) {
                                b.uvs[vi as usize] = t;
                            }
                        }
                        vi
                    } else if let Some(&id) = extra.get(&(vi, ti, ni)) {
                        id
                    } else {
                        if b.positions.len() >= u32::MAX as usize {
                            return Err(parse_err(
                                path,
                                format!("line {}", i + 1),
                                "more than 2^32 - 1 vertices",
                            ));
                        }
                        let n = attrs.vn.get(ni as usize).copied().unwrap_or(Vec3::ZERO);
                        let t = attrs.vt.get(ti as usize).copied().unwrap_or(Vec2::ZERO);
                        let id = b.push_vertex(b.positions[vi as usize], n, t);
                        extra.insert((vi, ti, ni), id);
                        id
                    };
                    face.push(id);
                }
                if face.len() < 3 {
                    continue; // points and two-vertex lines are ignored
                }
                model_face += 1;
                let material = material.map_or(NO_MATERIAL, |m| m as u32);
                if face.len() == 3 {
                    b.triangles.push(Triangle {
                        v: [face[0], face[1], face[2]],
                        material,
                    });
                } else {
                    b.push_polygon(
                        &face,
                        material,
                        &format!("'{model_name}' face {model_face}"),
                    );
                }
            }
            "o" | "g" => {
                if model_has_faces {
                    (model, model_has_faces, model_face) = (model.wrapping_add(1), false, 0);
                    extra.clear();
                }
                model_name = line.trim_start()[1..].trim().to_string();
                if model_name.is_empty() {
                    model_name = "unnamed_object".to_string();
                }
            }
            "mtllib" => {
                let name = line.trim_start()["mtllib".len()..].trim();
                for m in load_mtllib(path, dir, name, opts, state) {
                    mat_map.insert(m.name.clone(), state.materials.len());
                    state.materials.push(m);
                }
            }
            "usemtl" => {
                let name = line.trim_start()["usemtl".len()..].trim();
                let new = mat_map.get(name).copied();
                if new != material && model_has_faces {
                    (model, model_has_faces, model_face) = (model.wrapping_add(1), false, 0);
                    extra.clear();
                }
                material = new;
            }
            _ => {}
        }
    }
    // Remove the positions no face uses (they would widen nothing, but the mesh keeps only
    // vertices its triangles use), keeping the order of the rest.
    if owner.contains(&FREE) {
        let n = b.positions.len();
        let mut remap: Vec<u32> = Vec::with_capacity(n);
        let mut kept = 0u32;
        // Slots past the file's positions (k >= owner.len()) are appended vertices: all used.
        for k in 0..n {
            remap.push(kept);
            if owner.get(k).is_none_or(|o| *o != FREE) {
                b.positions[kept as usize] = b.positions[k];
                b.normals[kept as usize] = b.normals[k];
                b.uvs[kept as usize] = b.uvs[k];
                kept += 1;
            }
        }
        b.positions.truncate(kept as usize);
        b.normals.truncate(kept as usize);
        b.uvs.truncate(kept as usize);
        for t in &mut b.triangles {
            t.v = t.v.map(|k| remap[k as usize]);
        }
    }
    Ok(())
}

/// A face corner `v`, `v/t`, `v//n` or `v/t/n` (1-based, or negative: relative to the count so
/// far) as 0-based indices; `u32::MAX` for a missing texture coordinate or normal. `scan` has
/// already checked every corner, so `None` does not happen for a file that got here.
fn resolve_corner(corner: &str, nv: usize, nvt: usize, nvn: usize) -> Option<(u32, u32, u32)> {
    let mut out = [u32::MAX; 3];
    for (k, part) in corner.split('/').enumerate() {
        let count = [nv, nvt, nvn].get(k).copied()?;
        if part.is_empty() {
            if k == 0 {
                return None;
            }
            continue;
        }
        let x: i64 = part.parse().ok()?;
        let r = if x < 0 {
            (count as i64).checked_add(x)?
        } else {
            x - 1
        };
        if r < 0 || r >= count as i64 {
            return None;
        }
        out[k] = u32::try_from(r).ok()?;
    }
    Some((out[0], out[1], out[2]))
}

/// One `mtllib` line: resolves, reads and parses its MTL files. Returns their materials (in
/// order); warnings, and in strict mode the first missing file as an error, go to `st`.
fn load_mtllib(
    obj: &Path,
    dir: &Path,
    raw: &str,
    opts: &LoadOptions,
    st: &mut MtlState,
) -> Vec<MtlMaterial> {
    // `mtllib a.mtl b.mtl` names two files, unless the whole names one that exists.
    let names: Vec<&str> = match resolve_reference(dir, raw) {
        Ok(_) => vec![raw],
        Err(_) if raw.split_whitespace().count() > 1 => raw.split_whitespace().collect(),
        Err(_) => vec![raw],
    };
    let mut out = Vec::new();
    for name in names {
        let read = match resolve_reference(dir, name) {
            Ok(p) => std::fs::read(&p)
                .map(|b| (p.clone(), b))
                .map_err(|e| (p, e.to_string())),
            Err(p) => Err((p, "file not found".to_string())),
        };
        match read {
            Ok((mtl_path, bytes)) => {
                let text = String::from_utf8_lossy(&bytes);
                out.extend(parse_mtl(&text, &mtl_path, &mut st.warnings));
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
    out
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
                disp: None,
                bump: None,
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
            "map_kd" | "map_d" | "disp" | "bump" | "map_bump" => match parse_map(rest, line_no) {
                Some(m) => match key.as_str() {
                    "map_kd" => cur.map_kd = Some(m),
                    "map_d" => cur.map_d = Some(m),
                    "disp" => cur.disp = Some(m),
                    _ => cur.bump = Some(m),
                },
                None => warn(warnings, &format!("'{key}' without a file name; ignored")),
            },
            _ => {}
        }
    }
    out
}

/// Parses `map_* [options] file name`: `-clamp on`, `-bm mult` and `-mm base gain` are
/// honoured, other options are skipped.
fn parse_map(rest: &str, line: usize) -> Option<MapRef> {
    let toks: Vec<&str> = rest.split_whitespace().collect();
    let mut i = 0;
    let mut clamp = false;
    let mut bm = 1.0;
    let mut mm = (0.0, 1.0);
    let num = |t: Option<&&str>| {
        t.and_then(|t| t.parse::<f32>().ok())
            .filter(|v| v.is_finite())
    };
    while i < toks.len() && toks[i].starts_with('-') && toks[i].len() > 1 {
        let opt = toks[i].to_ascii_lowercase();
        i += 1;
        let is_num = |t: &&str| t.parse::<f32>().is_ok();
        match opt.as_str() {
            "-clamp" => {
                clamp = toks.get(i).is_some_and(|t| t.eq_ignore_ascii_case("on"));
                i += 1;
            }
            "-bm" => {
                bm = num(toks.get(i)).unwrap_or(bm);
                i += 1;
            }
            "-mm" => {
                mm = (
                    num(toks.get(i)).unwrap_or(mm.0),
                    num(toks.get(i + 1)).unwrap_or(mm.1),
                );
                i += 2;
            }
            "-blendu" | "-blendv" | "-boost" | "-cc" | "-imfchan" | "-texres" | "-type" => i += 1,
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
    (!file.is_empty()).then_some(MapRef {
        file,
        clamp,
        bm,
        mm,
        line,
    })
}

/// What a material does without a texture of `kind` that it names.
fn fallback(kind: TexKind) -> &'static str {
    match kind {
        TexKind::Height => "no displacement",
        _ => "using the material colour",
    }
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
    // Per material: request index for map_Kd, map_d and the height map (disp, else bump).
    let mut wanted: Vec<[Option<usize>; 3]> = Vec::with_capacity(mats.len());
    for m in mats {
        let mut w = [None, None, None];
        let height = if !opts.height_maps {
            (&None, "")
        } else if m.disp.is_some() {
            (&m.disp, "disp")
        } else {
            (&m.bump, "bump")
        };
        for (slot, (map, kind, stmt)) in [
            (&m.map_kd, TexKind::Color, "map_Kd"),
            (&m.map_d, TexKind::Alpha, "map_d"),
            (height.0, TexKind::Height, height.1),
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
                        "{}: {element}: texture '{}' not found (looked for {}); {}",
                        m.mtl_file.display(),
                        map.file,
                        path.display(),
                        fallback(kind)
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
        let mut slots = [None, None, None];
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
                    "{}: {element}: cannot decode texture {name} ({err}); {}",
                    m.mtl_file.display(),
                    fallback(requests[req].kind)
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
            height: slots[2].map(|texture| match (&m.disp, &m.bump) {
                (Some(d), _) => HeightMap {
                    texture,
                    offset: d.mm.0,
                    gain: d.mm.1,
                },
                (None, b) => {
                    let bm = b.as_ref().map_or(1.0, |b| b.bm);
                    HeightMap {
                        texture,
                        offset: -0.5 * bm,
                        gain: bm,
                    }
                }
            }),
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

/// Numbers of `v`, `vt` and `vn` lines.
#[derive(Clone, Copy)]
struct Counts {
    v: usize,
    vt: usize,
    vn: usize,
}

/// Checks the face lines of the file: every index must parse and be in range, and counts the
/// vertex lines. With `full`, the `v`/`vt`/`vn` lines are parsed too (only done to explain a
/// parse error with the line's number). Returns the first problem found.
fn scan(
    path: &Path,
    text: &str,
    full: bool,
    mut usemtl: Option<&mut Vec<String>>,
) -> Result<Counts, MeshError> {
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
                    return Err(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "cannot parse position (expected 3 numbers)",
                    ));
                }
                if rest.len() == 4 && rest[3].parse::<f32>() == Ok(0.0) {
                    return Err(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "w is zero",
                    ));
                }
                if rest.len() == 5 || rest.len() > 6 {
                    return Err(parse_err(
                        path,
                        format!("line {ln}: vertex {nv}"),
                        "expected x y z [w] or x y z r g b",
                    ));
                }
            }
            "vt" => {
                nvt += 1;
                if full && !floats(words, 2) {
                    return Err(parse_err(
                        path,
                        format!("line {ln}: texture coordinate {nvt}"),
                        "cannot parse (expected u v)",
                    ));
                }
            }
            "vn" => {
                nvn += 1;
                if full && !floats(words, 3) {
                    return Err(parse_err(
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
                                return Err(parse_err(
                                    path,
                                    element(),
                                    format!("malformed corner '{corner}'"),
                                ));
                            }
                            continue;
                        }
                        let Ok(x) = part.parse::<i64>() else {
                            return Err(parse_err(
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
                            return Err(MeshError::IndexOutOfRange {
                                file: path.to_path_buf(),
                                element: element(),
                                what,
                                index: x,
                                count,
                            });
                        }
                    }
                    if parts > 3 {
                        return Err(parse_err(
                            path,
                            element(),
                            format!("malformed corner '{corner}'"),
                        ));
                    }
                }
                if corners == 0 {
                    return Err(parse_err(path, element(), "face without vertices"));
                }
            }
            "usemtl" => {
                let name = line.trim_start()["usemtl".len()..].trim();
                if name.is_empty() {
                    return Err(parse_err(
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
    Ok(Counts {
        v: nv,
        vt: nvt,
        vn: nvn,
    })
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
