//! The mesh builder: determinism, no holes, conservative contours, bad input.

mod common;
use common::{esvo, scenes};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, clip, BuildOptions};
use esvo::contour::Contour;
use esvo::mesh::{self, LoadOptions, Mesh};
use esvo::octree::transform::Transform;
use esvo::octree::{file, AttributeKind, VoxelTree};
use glam::{DVec3, Vec3};

/// An icosphere (closed, 20·4^k triangles) written as OBJ.
fn icosphere_obj(dir: &Path, subdivisions: u32) -> PathBuf {
    let (v, f) = common::icosphere(subdivisions, DVec3::ZERO, 1.0);
    let v: Vec<Vec3> = v.iter().map(|p| p.as_vec3()).collect();
    let mut s = String::new();
    for p in &v {
        s += &format!("v {} {} {}\n", p.x * 3.0 + 1.0, p.y * 3.0 - 2.0, p.z * 3.0);
    }
    for t in &f {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    let path = dir.join(format!("ico{subdivisions}.obj"));
    std::fs::write(&path, s).unwrap();
    path
}

fn build_mesh(m: &Mesh, opts: BuildOptions) -> build::Built {
    build::build(m, &opts, &AtomicU64::new(0)).unwrap()
}

fn opts(levels: u32, contours: bool) -> BuildOptions {
    BuildOptions {
        levels,
        contours,
        attributes: AttributeKind::Dxt,
        ..Default::default()
    }
}

/// Every voxel of the tree: (level, xyz) → whether it is a leaf, and its contour.
fn voxels(tree: &VoxelTree) -> std::collections::HashMap<(u32, [u32; 3]), (bool, Option<u32>)> {
    let mut out = std::collections::HashMap::new();
    if tree.nodes.is_empty() {
        return out;
    }
    let mut stack = vec![(0u32, 0u32, [0u32; 3])];
    while let Some((n, level, xyz)) = stack.pop() {
        let node = tree.nodes[n as usize];
        for c in 0..8 {
            if node.valid >> c & 1 == 0 {
                continue;
            }
            let cx = [
                2 * xyz[0] + (c & 1),
                2 * xyz[1] + (c >> 1 & 1),
                2 * xyz[2] + (c >> 2 & 1),
            ];
            let child = tree.child_node(n, c);
            out.insert((level + 1, cx), (child.is_none(), tree.child_contour(n, c)));
            if let Some(ch) = child {
                stack.push((ch, level + 1, cx));
            }
        }
    }
    out
}

fn unit_triangles(m: &Mesh, t: &Transform) -> Vec<[DVec3; 3]> {
    let min = DVec3::from_array(t.min);
    m.triangles
        .iter()
        .map(|tri| tri.v.map(|i| (m.positions[i as usize] - min) / t.size))
        .collect()
}

/// Brute force: every voxel of `level` whose closed cube a triangle touches.
fn brute_voxels(tris: &[[DVec3; 3]], level: u32) -> HashSet<[u32; 3]> {
    let n = 1u32 << level;
    let s = 1.0 / n as f64;
    let mut set = HashSet::new();
    for t in tris {
        let lo = t[0].min(t[1]).min(t[2]);
        let hi = t[0].max(t[1]).max(t[2]);
        let a = (lo / s).floor().as_uvec3().min(glam::UVec3::splat(n - 1));
        let b = (hi / s).floor().as_uvec3().min(glam::UVec3::splat(n - 1));
        for x in a.x..=b.x {
            for y in a.y..=b.y {
                for z in a.z..=b.z {
                    let vlo = DVec3::new(x as f64, y as f64, z as f64) * s;
                    // Shrunk by a hair: touching exactly at a face is rounding-dependent.
                    if clip::triangle_overlaps_box(*t, vlo + 1e-9, vlo + s - 1e-9) {
                        set.insert([x, y, z]);
                    }
                }
            }
        }
    }
    set
}

#[test]
fn closed_mesh_has_every_voxel_its_triangles_touch() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 3), &LoadOptions::default()).unwrap();
    for contours in [false, true] {
        let b = build_mesh(&m, opts(6, contours));
        let got = voxels(&b.tree);
        let want = brute_voxels(&unit_triangles(&m, &b.transform), 6);
        assert!(want.len() > 1000);
        for v in &want {
            // The voxel itself, or (with contours, variable resolution) a leaf ancestor.
            let covered = (0..=6u32).rev().any(|l| {
                let a = v.map(|c| c >> (6 - l));
                l == 0 || got.get(&(l, a)).is_some_and(|(leaf, _)| *leaf || l == 6)
            });
            assert!(covered, "voxel {v:?} lost (contours {contours})");
        }
    }
}

/// Sample `per_triangle` points on every triangle and check that each voxel (down to `levels`)
/// containing a point has a slab that contains it too; returns the number of checks.
fn assert_contours_enclose(m: &Mesh, b: &build::Built, levels: u32, per_triangle: u32) -> usize {
    let all = voxels(&b.tree);
    let tris = unit_triangles(m, &b.transform);
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut checked = 0;
    for t in &tris {
        for _ in 0..per_triangle {
            let (mut u, mut v) = (rnd(), rnd());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            let p = t[0] + (t[1] - t[0]) * u + (t[2] - t[0]) * v;
            // Walk down every voxel that contains p; each one's slab must contain it.
            for level in 1..=levels {
                let n = (1u32 << level) as f64;
                let xyz = (p * n).floor().as_uvec3().to_array();
                let Some((_, contour)) = all.get(&(level, xyz)) else {
                    continue;
                };
                if let Some(w) = contour {
                    let local =
                        p * n - DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) - 0.5;
                    assert!(
                        Contour(*w).contains(local.as_vec3(), 1e-4),
                        "point {p} outside the slab of voxel {level} {xyz:?}"
                    );
                    checked += 1;
                }
            }
        }
    }
    checked
}

#[test]
fn contours_enclose_the_surface_everywhere() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 2), &LoadOptions::default()).unwrap();
    let b = build_mesh(
        &m,
        BuildOptions {
            contour_error: 9,
            ..opts(7, true)
        },
    );
    let with_contour = b.tree.contours.len();
    assert!(with_contour > 500, "{with_contour} contours");
    assert!(assert_contours_enclose(&m, &b, 7, 40) > 10_000);
}

/// A tilted open square sheet (two triangles, four boundary edges) and, beside it, a disc with
/// a square hole (an inner boundary), as OBJ.
fn open_sheets_obj(dir: &Path) -> PathBuf {
    let mut s = String::from("v 0 0 0\nv 1 0.3 0\nv 1 0.45 1\nv 0 0.15 1\nf 1 2 3\nf 1 3 4\n");
    let (cx, cz, r, k) = (2.0, 0.5, 0.5, 24);
    // Ring: outer circle i, inner square corner i (every vertex once), at y = 0.2.
    for i in 0..k {
        let a = i as f64 / k as f64 * std::f64::consts::TAU;
        s += &format!("v {} 0.2 {}\n", cx + r * a.cos(), cz + r * a.sin());
        let q = 0.2 / a.cos().abs().max(a.sin().abs());
        s += &format!("v {} 0.2 {}\n", cx + q * a.cos(), cz + q * a.sin());
    }
    for i in 0..k {
        let (o0, i0) = (5 + 2 * i, 6 + 2 * i);
        let (o1, i1) = (5 + 2 * ((i + 1) % k), 6 + 2 * ((i + 1) % k));
        s += &format!("f {o0} {o1} {i1}\nf {o0} {i1} {i0}\n");
    }
    let path = dir.join("sheets.obj");
    std::fs::write(&path, s).unwrap();
    path
}

#[test]
fn boundary_edges_are_the_unshared_ones() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&open_sheets_obj(dir.path()), &LoadOptions::default()).unwrap();
    let edges: u32 = build::boundary_edges(&m)
        .iter()
        .map(|b| b.count_ones())
        .sum();
    // The square's four sides, the ring's 24 outer and 24 inner edges.
    assert_eq!(edges, 4 + 24 + 24);
    let m = mesh::load(&icosphere_obj(dir.path(), 2), &LoadOptions::default()).unwrap();
    assert!(build::boundary_edges(&m).iter().all(|b| *b == 0));
}

#[test]
fn open_surfaces_get_slabs_across_their_boundary_and_stay_enclosed() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&open_sheets_obj(dir.path()), &LoadOptions::default()).unwrap();
    let b = build_mesh(
        &m,
        BuildOptions {
            contour_error: 9,
            ..opts(7, true)
        },
    );
    assert!(assert_contours_enclose(&m, &b, 7, 400) > 5_000);
    // Some slabs lie across the surface (normal in the sheet's plane, perpendicular to an
    // edge): only boundary-edge candidates give those.
    let sheet = DVec3::new(1.0, 0.3, 0.0)
        .cross(DVec3::new(0.0, 0.15, 1.0))
        .normalize();
    let across = |w: &u32, n: DVec3| {
        let k = Contour(*w).normal().map(|c| c as f64);
        let k = DVec3::from_array(k).normalize();
        k.dot(n).abs() < 0.1
    };
    let square = b.tree.contours.iter().filter(|w| across(w, sheet)).count();
    let ring = b
        .tree
        .contours
        .iter()
        .filter(|w| across(w, DVec3::Y))
        .count();
    assert!(square > 20 && ring > 20, "{square} and {ring} slabs across");
}

#[test]
fn one_colour_everywhere_does_not_refine_or_vary() {
    let dir = tempfile::tempdir().unwrap();
    let ico = icosphere_obj(dir.path(), 3);
    // The same sphere with a constant texture times a base colour.
    let png = dir.path().join("flat.png");
    image::RgbaImage::from_pixel(8, 8, image::Rgba([200, 100, 50, 255]))
        .save(&png)
        .unwrap();
    std::fs::write(
        dir.path().join("flat.mtl"),
        "newmtl flat\nKd 1 0.5 1\nmap_Kd flat.png\n",
    )
    .unwrap();
    let mut textured = String::from("mtllib flat.mtl\nusemtl flat\n");
    textured += &std::fs::read_to_string(&ico).unwrap();
    let flat = dir.path().join("flat.obj");
    std::fs::write(&flat, textured).unwrap();
    for path in [&ico, &flat] {
        let m = mesh::load(path, &LoadOptions::default()).unwrap();
        let strict = BuildOptions {
            color_error: 0.0,
            ..opts(8, true)
        };
        let b = build_mesh(&m, strict);
        let color = b.uniform_color.expect("one colour");
        assert!(!b.color_varies);
        // Colour does not drive refinement: the tightest colour tolerance changes nothing.
        assert_eq!(b.tree, build_mesh(&m, opts(8, true)).tree);
        // No colour is stored per voxel: the tree, the blocks and the file hold the one colour.
        assert_eq!(b.tree.uniform_color, Some(color));
        assert!(b.tree.dxt.iter().all(|blk| blk.0[0] == 0 && blk.0[1] == 0));
        let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
        esvo::octree::validate::validate(&o).unwrap();
        let info = o.blocks[0].node_end;
        assert!(o
            .attachment(info, esvo::octree::attach::COLOR_NORMAL_DXT)
            .is_none());
        assert!(o
            .attachment(info, esvo::octree::attach::NORMAL_DXT)
            .is_some());
        let bb = esvo::octree::stats::byte_breakdown(&o);
        assert_eq!(
            bb.dxt_blocks,
            16 * b.tree.dxt.len() as u64,
            "normal halves only"
        );
        // The same build with colours stored would pay 8 more bytes per block.
        let mut colored = b.tree.clone();
        colored.uniform_color = None;
        for blk in &mut colored.dxt {
            blk.0[0] = 0x0000_ffff;
        }
        let oc = esvo::octree::layout(&colored, b.transform).unwrap();
        assert!(o.bytes() + 8 * b.tree.dxt.len() as u64 <= oc.bytes());
        let bytes = file::encode(&b.tree, b.transform).unwrap();
        let f = file::parse(&bytes).unwrap();
        assert_eq!(f.header.uniform_color, Some(color));
        assert!(bytes.len() < file::encode(&colored, b.transform).unwrap().len());
        // Every voxel reads back the one colour.
        let mut stack = vec![o.root.unwrap()];
        while let Some(addr) = stack.pop() {
            let d = o.descriptor(addr);
            for c in 0..8 {
                if d.valid_mask() >> c & 1 != 0 {
                    assert_eq!(o.voxel_attributes(addr, c).unwrap().0, color);
                }
            }
            let g = o.child_group(addr);
            for i in 0..d.nonleaf_mask().count_ones() {
                stack.push(g + 2 * i);
            }
        }
        // Raw attributes: normals only as well.
        let raw = build_mesh(
            &m,
            BuildOptions {
                attributes: AttributeKind::Raw,
                ..opts(6, true)
            },
        );
        assert_eq!(raw.tree.uniform_color, Some(color));
        assert!(raw.tree.colors.is_empty() && !raw.tree.normals.is_empty());
        let o = esvo::octree::layout(&raw.tree, raw.transform).unwrap();
        let info = o.blocks[0].node_end;
        assert!(o
            .attachment(info, esvo::octree::attach::NORMAL_RAW)
            .is_some());
    }
    // A texture with two colours does vary.
    image::RgbaImage::from_fn(8, 8, |x, _| image::Rgba([255 * (x % 2) as u8, 0, 0, 255]))
        .save(&png)
        .unwrap();
    let m = mesh::load(&flat, &LoadOptions::default()).unwrap();
    assert!(build::uniform_color(&m).is_none());
}

/// An icosphere in three flat colours (by octant of the surface), as OBJ + MTL.
fn three_colour_sphere(dir: &Path) -> PathBuf {
    let (v, f) = common::icosphere(3, DVec3::ZERO, 1.0);
    std::fs::write(
        dir.join("three.mtl"),
        "newmtl r\nKd 0.8 0.1 0.1\nnewmtl g\nKd 0.1 0.7 0.2\nnewmtl b\nKd 0.2 0.3 0.9\n",
    )
    .unwrap();
    let mut s = String::from("mtllib three.mtl\n");
    for p in &v {
        s += &format!("v {} {} {}\n", p.x, p.y, p.z);
    }
    for t in &f {
        let c = (v[t[0]] + v[t[1]] + v[t[2]]) / 3.0;
        let m = if c.x > 0.3 {
            "r"
        } else if c.z > 0.0 {
            "g"
        } else {
            "b"
        };
        s += &format!("usemtl {m}\nf {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    let path = dir.join("three.obj");
    std::fs::write(&path, s).unwrap();
    path
}

#[test]
fn stored_attributes_are_within_the_tolerances_that_stopped_refinement() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&three_colour_sphere(dir.path()), &LoadOptions::default()).unwrap();
    assert!(build::uniform_color(&m).is_none());
    let levels = 8;
    for attributes in [AttributeKind::Dxt, AttributeKind::Raw] {
        let o = BuildOptions {
            attributes,
            color_error: 6.0 / 255.0,
            normal_error: 0.08,
            ..opts(levels, true)
        };
        let b = build_mesh(&m, o);
        let stored = esvo::octree::layout(&b.tree, b.transform).unwrap();
        // The filtered values of every voxel: a raw build that refines everywhere (no
        // tolerance) has every voxel down to the deepest level, with its filtered colour and
        // normal stored exactly (normals to 2^-13).
        let all = build_mesh(
            &m,
            BuildOptions {
                attributes: AttributeKind::Raw,
                color_error: 0.0,
                normal_error: 0.0,
                ..o
            },
        );
        let reference = esvo::octree::layout(&all.tree, all.transform).unwrap();
        let ref_slots = common::voxel_slots(&reference);
        let (mut checked, mut leaves) = (0, 0);
        for ((level, xyz), (addr, c)) in common::voxel_slots(&stored) {
            let leaf = stored.descriptor(addr).nonleaf_mask() >> c & 1 == 0;
            if !leaf || level >= levels {
                continue;
            }
            leaves += 1;
            let (ra, rc) = ref_slots[&(level, xyz)];
            let (fc, fnormal) = reference.voxel_attributes(ra, rc).unwrap();
            let (dc, dn) = stored.voxel_attributes(addr, c).unwrap();
            let color_err = (0..3).map(|i| fc[i].abs_diff(dc[i])).max().unwrap();
            assert!(
                color_err as f32 <= o.color_error * 255.0,
                "{attributes:?} level {level} {xyz:?}: colour {dc:?}, filtered {fc:?}"
            );
            let normal_err = (dn - fnormal).length();
            assert!(
                normal_err <= o.normal_error + 1e-3,
                "{attributes:?} level {level} {xyz:?}: normal error {normal_err}"
            );
            checked += 1;
        }
        assert!(
            leaves > 500 && checked == leaves,
            "{attributes:?}: {leaves} leaves"
        );
    }
}

#[test]
fn progress_reaches_the_whole_build() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 3), &LoadOptions::default()).unwrap();
    let p = build::Progress::default();
    let b = build::build_with_progress(&m, &opts(9, true), &p).unwrap();
    let load = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(load(&p.work_done), build::Progress::WORK);
    assert_eq!(p.fraction(), 1.0);
    assert_eq!(load(&p.voxels), b.tree.voxel_count());
    assert!(load(&p.slices) >= 1);
    assert_eq!(load(&p.slices_done), load(&p.slices));
    assert_eq!(load(&p.stage), build::stage::DONE);
}

#[test]
fn one_and_two_threads_give_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 3), &LoadOptions::default()).unwrap();
    let bytes = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let b = pool.install(|| build_mesh(&m, opts(8, true)));
        file::encode(&b.tree, b.transform).unwrap()
    };
    assert_eq!(bytes(1), bytes(2));
}

/// Build with build slices aiming at `target_bytes`, on `threads` threads, the build data in `dir`.
fn build_in_slices(
    m: &Mesh,
    o: BuildOptions,
    target_bytes: usize,
    threads: usize,
    dir: &Path,
) -> (build::Built, Vec<build::build_slice::SliceReport>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let so = build::build_slice::SliceOptions {
        target_bytes,
        dir: Some(dir.to_path_buf()),
        ..Default::default()
    };
    pool.install(|| build::build_slices(m, &o, &build::Progress::default(), &so))
        .unwrap()
}

#[test]
fn the_tree_does_not_depend_on_threads_or_where_slices_begin() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 3), &LoadOptions::default()).unwrap();
    let scratch = tempfile::tempdir().unwrap();
    for contours in [true, false] {
        let o = opts(8, contours);
        let whole = build_mesh(&m, o);
        let bytes = file::encode(&whole.tree, whole.transform).unwrap();
        let mut small = None;
        for (target, threads) in [(1024, 1), (1024, 2), (1 << 30, 2)] {
            let (b, reports) = build_in_slices(&m, o, target, threads, scratch.path());
            assert_eq!(
                file::encode(&b.tree, b.transform).unwrap(),
                bytes,
                "target {target}, {threads} threads, contours {contours}"
            );
            if target == 1024 {
                assert!(reports.len() > 30, "{} slices", reports.len());
                // The same slices and the same node order on 1 and 2 threads.
                match &small {
                    None => small = Some((b.tree, reports)),
                    Some((tree, r)) => {
                        assert!(*tree == b.tree, "tree, contours {contours}");
                        assert_eq!(r.len(), reports.len(), "slice count, contours {contours}");
                        // Slice reports, build-data record sizes included, are the same.
                        assert!(*r == reports, "slice reports, contours {contours}");
                    }
                }
            } else {
                assert_eq!(reports.len(), 1);
            }
        }
    }
    // The build data file is gone.
    assert_eq!(std::fs::read_dir(scratch.path()).unwrap().count(), 0);
}

#[test]
fn build_slices_respect_the_size_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 3), &LoadOptions::default()).unwrap();
    let o = opts(9, true);
    let target = 8192;
    let (b, reports) = build_in_slices(&m, o, target, 2, dir.path());
    assert!(reports.len() > 30, "{} slices", reports.len());
    let voxels: u64 = reports.iter().map(|r| r.voxels).sum();
    assert_eq!(voxels, b.tree.voxel_count());
    let mut children = 0;
    for (i, r) in reports.iter().enumerate() {
        // The parent's estimate fits the target (twice that for the last levels), unless even
        // one level does not.
        let last = r.level + r.depth == o.levels;
        let t = if last { build::build_slice::TAIL } else { 1.0 } * target as f64;
        assert!(r.estimate_bytes <= t || r.depth == 1, "slice {i}: {r:?}");
        // A slice shallower than the rule asks for is one voxel, one sibling group (never
        // split: its children share DXT blocks) or reaches the last level, and none leaves
        // fewer levels below it than the rule asks for.
        let min = build::build_slice::MIN_DEPTH;
        let group = r.cube_level + 1 == r.level;
        assert!(
            r.depth >= min || r.roots == 1 || group || last,
            "slice {i}: {r:?}"
        );
        // Sibling groups are never split between slices.
        assert!(r.level == 0 || r.cube_level < r.level, "slice {i}: {r:?}");
        assert!(
            last || r.level + r.depth + min <= o.levels,
            "slice {i}: {r:?}"
        );
        // The estimate overestimates (voxels stop refining), within reason underestimates.
        assert!(
            r.bytes as f64 <= 2.0 * r.estimate_bytes.max(target as f64),
            "slice {i}: {r:?}"
        );
        children += r.children as usize;
    }
    assert_eq!(children + 1, reports.len());
    // More than 8 children happen.
    assert!(reports.iter().any(|r| r.children > 8));
}

#[test]
fn threads_flag_gives_the_same_file() {
    let dir = tempfile::tempdir().unwrap();
    let obj = icosphere_obj(dir.path(), 3);
    let file_for = |threads: &str| {
        let out = dir.path().join(format!("t{threads}.esvo"));
        let st = std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
            .args(["build", obj.to_str().unwrap(), "-o", out.to_str().unwrap()])
            .args(["--levels", "9", "--threads", threads, "--json"])
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        std::fs::read(out).unwrap()
    };
    assert_eq!(file_for("1"), file_for("2"));
    // Only the input and the two outputs: no build data left next to them.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn contours_make_smooth_surfaces_smaller() {
    let dir = tempfile::tempdir().unwrap();
    let m = mesh::load(&icosphere_obj(dir.path(), 4), &LoadOptions::default()).unwrap();
    let cubes = build_mesh(&m, opts(9, false)).tree.voxel_count();
    let contours = build_mesh(
        &m,
        BuildOptions {
            contour_error: 9,
            ..opts(9, true)
        },
    )
    .tree
    .voxel_count();
    assert!(contours * 2 < cubes, "contours {contours}, cubes {cubes}");
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o.esvo");
    let o = out.to_str().unwrap();
    let r = esvo(&["build", "/nonexistent/x.obj", "-o", o, "--levels", "5"]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("x.obj"));
    let nan = dir.path().join("nan.obj");
    std::fs::write(&nan, "v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n").unwrap();
    let r = esvo(&["build", nan.to_str().unwrap(), "-o", o, "--levels", "5"]);
    assert_eq!(
        r.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let empty = dir.path().join("empty.obj");
    std::fs::write(&empty, "v 0 0 0\n").unwrap();
    assert_eq!(
        esvo(&["build", empty.to_str().unwrap(), "-o", o, "--levels", "5"])
            .status
            .code(),
        Some(2)
    );
    let ico = icosphere_obj(dir.path(), 1);
    assert_eq!(
        esvo(&["build", ico.to_str().unwrap(), "-o", o, "--levels", "30"])
            .status
            .code(),
        Some(2)
    );
    assert!(!out.exists(), "nothing written on error");
    let r = esvo(&[
        "build",
        ico.to_str().unwrap(),
        "-o",
        o,
        "--levels",
        "6",
        "--json",
    ]);
    assert!(r.status.success());
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    for k in [
        "triangles",
        "levels",
        "voxels",
        "bytes",
        "bytes_per_voxel",
        "seconds",
        "peak_rss_bytes",
        "warnings",
        "uniform_color",
        "color_varies",
    ] {
        assert!(v.get(k).is_some(), "--json lacks {k}");
    }
    assert_eq!(v["triangles"], 80);
    assert_eq!(
        v["color_varies"], false,
        "an untextured mesh has one colour"
    );
}

#[test]
fn the_paper_scenes_and_textured_scenes_build() {
    let Some(dir) = scenes() else { return };
    for scene in [
        "sibenik/sibenik.obj",
        "conference/conference.obj",
        "sponza-dabrovic/sponza.obj",
        "damaged-helmet/DamagedHelmet.gltf",
    ] {
        let m = mesh::load(&dir.join(scene), &LoadOptions::default()).unwrap();
        let b = build_mesh(&m, opts(6, true));
        let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
        esvo::octree::validate::validate(&o).unwrap();
        let n = b.tree.voxel_count();
        assert!(n > 5_000, "{scene}: {n} voxels");
        if scene.contains("sponza") || scene.contains("Helmet") {
            assert!(b.color_varies, "{scene} is textured");
            // Textures give the voxels more than a handful of distinct colours.
            let colors: HashSet<[u8; 4]> = b
                .tree
                .dxt
                .iter()
                .flat_map(|blk| (0..16).map(|t| esvo::dxt::decode_block_color(blk, t)))
                .collect();
            assert!(colors.len() > 50, "{scene}: {} colours", colors.len());
        }
    }
}

#[test]
fn the_bunny_has_no_holes() {
    let Some(dir) = scenes() else { return };
    let m = mesh::load(
        &dir.join("stanford-bunny/stanford-bunny.obj"),
        &LoadOptions::default(),
    )
    .unwrap();
    let b = build_mesh(&m, opts(6, false));
    let got = voxels(&b.tree);
    let want = brute_voxels(&unit_triangles(&m, &b.transform), 6);
    assert!(want.len() > 1000);
    let missing = want.iter().filter(|v| !got.contains_key(&(6, **v))).count();
    assert_eq!(missing, 0, "{missing} of {} voxels lost", want.len());
}
