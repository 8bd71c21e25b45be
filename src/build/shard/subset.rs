//! Triangle subsets: what one shard reads instead of the mesh (layout in docs/DISTRIBUTED.md).
//!
//! The plan writes, once per shard, the triangles that the build data of the shard's slices
//! name (the union of their roots' triangle lists; a slice's descendants only ever hold
//! triangles of their ancestors), in increasing order of their index in the mesh, and renumbers
//! the triangle indices in those slices' build data to their rank in the subset. Each triangle
//! is stored as the builder uses it: its corners in the octree's unit cube (f64, as the plan
//! computed them), its boundary edges (which need the whole mesh to find), its material and its
//! three vertices' normal, UV and colour; then every material (those no triangle of the subset
//! uses without their textures) and the textures the subset's materials use, as their full
//! images, from which the mip chains are rebuilt exactly. A renumbering that keeps the order
//! keeps every computation of the build the same, so a shard makes the same fragments from its
//! subset as from the whole mesh.

use glam::{DVec3, Vec2, Vec3, Vec4};

use crate::mesh::{AlphaMode, LoadReport, Material, Mesh, Texture, Triangle, Wrap};

use super::{fnv, PlanError, FNV_START};

/// The triangle subset file of shard `index` of `shards`.
pub fn subset_file(index: u32, shards: u32) -> String {
    format!("shard-{index:04}-of-{shards:04}.tris")
}

pub(super) const SUBSET_MAGIC: [u8; 8] = *b"ESVOTRI1";
/// Magic, shard index and count, tag, triangle, material and texture counts, flags.
const SUBSET_HEADER: usize = 8 + 4 + 4 + 8 + 4 + 4 + 4 + 4;
/// Header flag: the triangles' vertices carry colours.
const HAS_COLORS: u32 = 1;

/// A shard's triangles, decoded: a mesh of them (three vertices each, no positions: the
/// builder uses `tris`), their unit-cube corners and boundary edges.
pub(super) struct Subset {
    pub(super) mesh: Mesh,
    pub(super) tris: Vec<[DVec3; 3]>,
    pub(super) boundary: Vec<u8>,
}

/// The tag of a shard's subset: a hash of what decides its contents (the mesh fingerprint, the
/// options, the cube, and the build data of the shard's slices as the plan made them), so a
/// subset file of another plan is recognised as stale.
pub(super) fn subset_tag(
    fingerprint: &str,
    options: &[u8],
    cube: &[String],
    records: &[&[u8]],
) -> u64 {
    let mut h = fnv(FNV_START, fingerprint.as_bytes());
    h = fnv(h, options);
    for c in cube {
        h = fnv(h, c.as_bytes());
    }
    for r in records {
        h = fnv(h, &(r.len() as u64).to_le_bytes());
        h = fnv(h, r);
    }
    h
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend((s.len() as u32).to_le_bytes());
    out.extend(s.as_bytes());
}

fn wrap_code(w: Wrap) -> u8 {
    match w {
        Wrap::Repeat => 0,
        Wrap::MirroredRepeat => 1,
        Wrap::ClampToEdge => 2,
    }
}

/// Encode the subset of `mesh` made of the triangles `tris` (increasing indices), with their
/// unit-cube corners `corners` and boundary edges `boundary` (indexed by mesh triangle; empty:
/// none), for shard `index` of `shards` with tag `tag`. Ends with a CRC-32 of all before it.
pub(super) fn encode_subset(
    mesh: &Mesh,
    corners: &[[DVec3; 3]],
    boundary: &[u8],
    tris: &[u32],
    index: u32,
    shards: u32,
    tag: u64,
) -> Vec<u8> {
    // The materials the subset uses, and their textures, renumbered in order.
    let mut used = vec![false; mesh.materials.len()];
    for &t in tris {
        used[mesh.triangles[t as usize].material as usize] = true;
    }
    let mut texture_map = vec![u32::MAX; mesh.textures.len()];
    let mut textures = Vec::new();
    for (m, _) in mesh.materials.iter().zip(&used).filter(|(_, &u)| u) {
        for t in [m.texture, m.alpha_texture].into_iter().flatten() {
            if texture_map[t as usize] == u32::MAX {
                texture_map[t as usize] = textures.len() as u32;
                textures.push(t);
            }
        }
    }
    let colors = mesh.colors.as_ref();
    let mut out = SUBSET_MAGIC.to_vec();
    for w in [index, shards] {
        out.extend(w.to_le_bytes());
    }
    out.extend(tag.to_le_bytes());
    for w in [
        tris.len() as u32,
        mesh.materials.len() as u32,
        textures.len() as u32,
        if colors.is_some() { HAS_COLORS } else { 0 },
    ] {
        out.extend(w.to_le_bytes());
    }
    let f32s = |out: &mut Vec<u8>, v: &[f32]| v.iter().for_each(|x| out.extend(x.to_le_bytes()));
    for &t in tris {
        let tri = mesh.triangles[t as usize];
        for c in corners[t as usize] {
            for x in c.to_array() {
                out.extend(x.to_le_bytes());
            }
        }
        out.push(boundary.get(t as usize).copied().unwrap_or(0));
        out.extend(tri.material.to_le_bytes());
        for v in tri.v.map(|v| v as usize) {
            f32s(&mut out, &mesh.normals[v].to_array());
            f32s(&mut out, &mesh.uvs[v].to_array());
            if let Some(c) = colors {
                f32s(&mut out, &c[v].to_array());
            }
        }
    }
    for (m, &u) in mesh.materials.iter().zip(&used) {
        put_str(&mut out, &m.name);
        f32s(&mut out, &m.base_color.to_array());
        let tex = |t: Option<u32>| match t {
            Some(t) if u => texture_map[t as usize],
            _ => u32::MAX,
        };
        out.extend(tex(m.texture).to_le_bytes());
        out.extend(tex(m.alpha_texture).to_le_bytes());
        let (mode, cut) = match m.alpha_mode {
            AlphaMode::Opaque => (0u8, 0.0f32),
            AlphaMode::Mask(c) => (1, c),
            AlphaMode::Blend => (2, 0.0),
        };
        out.push(mode);
        out.extend(cut.to_le_bytes());
    }
    for &t in &textures {
        let t = &mesh.textures[t as usize];
        out.extend(t.width.to_le_bytes());
        out.extend(t.height.to_le_bytes());
        out.extend([wrap_code(t.wrap_s), wrap_code(t.wrap_t), t.is_srgb() as u8]);
        put_str(&mut out, &t.source);
        out.extend(t.rgba8());
    }
    let crc = crc32fast::hash(&out);
    out.extend(crc.to_le_bytes());
    out
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let s = self
            .b
            .get(self.at..self.at.saturating_add(n))
            .ok_or_else(|| format!("truncated at byte {}", self.at))?;
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    fn f32(&mut self) -> Result<f32, String> {
        Ok(f32::from_bits(self.u32()?))
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8")))
    }
    fn str(&mut self) -> Result<String, String> {
        let n = self.u32()? as usize;
        let at = self.at;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| format!("bad name at byte {at}"))
    }
}

fn wrap_of(c: u8) -> Result<Wrap, String> {
    Ok(match c {
        0 => Wrap::Repeat,
        1 => Wrap::MirroredRepeat,
        2 => Wrap::ClampToEdge,
        c => return Err(format!("unknown wrap mode {c}")),
    })
}

/// Read and check shard `index` of `shards`'s subset file at `path`: its header must carry the
/// shard and the `tag` (else it is stale: another plan's, or another shard's), its length and
/// CRC-32 the manifest's `bytes` and `crc` (else it is corrupt), and every index must be in
/// range.
#[allow(clippy::too_many_arguments)]
pub(super) fn read_subset(
    path: &std::path::Path,
    index: u32,
    shards: u32,
    tag: u64,
    triangles: u32,
    bytes: u64,
    crc: u32,
) -> Result<Subset, PlanError> {
    let bad =
        |what: String| PlanError::Input(format!("{}: {what}; rerun the plan", path.display()));
    let b = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad("missing (the plan writes it)".into()))
        }
        Err(e) => return Err(PlanError::Io(path.to_path_buf(), e)),
    };
    if b.len() < SUBSET_HEADER + 4 || b[..8] != SUBSET_MAGIC {
        return Err(bad("corrupt: not a triangle subset file (header)".into()));
    }
    let word = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4"));
    let (i, k) = (word(8), word(12));
    let t = u64::from_le_bytes(b[16..24].try_into().expect("8"));
    if (i, k) != (index, shards) {
        return Err(bad(format!("stale: holds the triangles of shard {i}/{k}")));
    }
    if t != tag {
        return Err(bad(format!(
            "stale: written for another plan (tag {t:016x}, the manifest's {tag:016x})"
        )));
    }
    let (body, sum) = b.split_at(b.len() - 4);
    if b.len() as u64 != bytes
        || crc32fast::hash(body) != u32::from_le_bytes(sum.try_into().expect("4"))
        || crc32fast::hash(body) != crc
    {
        return Err(bad(format!(
            "corrupt: {} bytes that fail their checksum (the manifest says {bytes} bytes, CRC {crc:08x})",
            b.len()
        )));
    }
    decode_subset(body, triangles).map_err(|e| bad(format!("corrupt: {e}")))
}

fn decode_subset(body: &[u8], triangles: u32) -> Result<Subset, String> {
    let mut r = Reader {
        b: body,
        at: SUBSET_HEADER - 16,
    };
    let (n, nm, nt, flags) = (r.u32()?, r.u32()?, r.u32()?, r.u32()?);
    if n != triangles {
        return Err(format!("{n} triangles, the manifest says {triangles}"));
    }
    if nm == 0 || flags & !HAS_COLORS != 0 {
        return Err(format!("{nm} materials, flags {flags:#x}"));
    }
    let with_colors = flags & HAS_COLORS != 0;
    let per = 72 + 1 + 4 + 3 * (20 + 16 * with_colors as usize);
    if (n as usize).saturating_mul(per) > body.len() {
        return Err(format!("{n} triangles do not fit in {} bytes", body.len()));
    }
    let n = n as usize;
    let mut tris = Vec::with_capacity(n);
    let mut boundary = Vec::with_capacity(n);
    let mut triangles = Vec::with_capacity(n);
    let mut normals = Vec::with_capacity(3 * n);
    let mut uvs = Vec::with_capacity(3 * n);
    let mut colors = Vec::with_capacity(if with_colors { 3 * n } else { 0 });
    for i in 0..n {
        let mut c = [DVec3::ZERO; 3];
        for p in &mut c {
            *p = DVec3::new(r.f64()?, r.f64()?, r.f64()?);
            if !p.is_finite() {
                return Err(format!("triangle {i}: corner not finite"));
            }
        }
        tris.push(c);
        let e = r.u8()?;
        if e > 7 {
            return Err(format!("triangle {i}: boundary mask {e:#x}"));
        }
        boundary.push(e);
        let material = r.u32()?;
        if material >= nm {
            return Err(format!("triangle {i}: material {material} of {nm}"));
        }
        let v = 3 * i as u32;
        triangles.push(Triangle {
            v: [v, v + 1, v + 2],
            material,
        });
        for _ in 0..3 {
            normals.push(Vec3::new(r.f32()?, r.f32()?, r.f32()?));
            uvs.push(Vec2::new(r.f32()?, r.f32()?));
            if with_colors {
                colors.push(Vec4::new(r.f32()?, r.f32()?, r.f32()?, r.f32()?));
            }
        }
    }
    let mut materials = Vec::with_capacity(nm.min(1 << 16) as usize);
    for j in 0..nm {
        let name = r.str()?;
        let base_color = Vec4::new(r.f32()?, r.f32()?, r.f32()?, r.f32()?);
        let tex = |t: u32| -> Result<Option<u32>, String> {
            match t {
                u32::MAX => Ok(None),
                t if t < nt => Ok(Some(t)),
                t => Err(format!("material {j}: texture {t} of {nt}")),
            }
        };
        let texture = tex(r.u32()?)?;
        let alpha_texture = tex(r.u32()?)?;
        let (mode, cut) = (r.u8()?, r.f32()?);
        let alpha_mode = match mode {
            0 => AlphaMode::Opaque,
            1 => AlphaMode::Mask(cut),
            2 => AlphaMode::Blend,
            m => return Err(format!("material {j}: alpha mode {m}")),
        };
        materials.push(Material {
            name,
            base_color,
            texture,
            alpha_texture,
            alpha_mode,
            // A shard builds triangles that are already displaced (or not at all).
            height: None,
        });
    }
    let mut textures = Vec::with_capacity(nt.min(1 << 16) as usize);
    for j in 0..nt {
        let (w, h) = (r.u32()?, r.u32()?);
        let (ws, wt, srgb) = (wrap_of(r.u8()?)?, wrap_of(r.u8()?)?, r.u8()?);
        let source = r.str()?;
        let len = (w as usize)
            .checked_mul(h as usize)
            .and_then(|x| x.checked_mul(4))
            .ok_or_else(|| format!("texture {j}: {w}x{h}"))?;
        let texels = r.take(len)?;
        let mut t = Texture::from_rgba8(w, h, texels, srgb != 0, ws, wt)
            .ok_or_else(|| format!("texture {j}: {w}x{h}"))?;
        t.source = source;
        textures.push(t);
    }
    if r.at != body.len() {
        return Err(format!("{} bytes after the textures", body.len() - r.at));
    }
    let mesh = Mesh {
        positions: Vec::new(),
        normals,
        uvs,
        colors: with_colors.then_some(colors),
        triangles,
        materials,
        textures,
        bounds: (DVec3::ZERO, DVec3::ONE),
        report: LoadReport::default(),
    };
    Ok(Subset {
        mesh,
        tris,
        boundary,
    })
}
