#!/usr/bin/env python3
"""Writes the seed corpus of the mesh-reader fuzz targets (obj_load, ply_load, gltf_load)
into fuzz/corpus/<target>/. Small files that reach every reader path: n-gons (convex,
non-convex, self-intersecting, non-planar), normals/uvs, materials, vertex colours, every PLY
encoding and scalar type, glTF embedded buffers, GLB chunks, strips/fans, node transforms,
COLOR_0 in float/u8/u16, KHR_texture_transform."""
import base64, json, os, struct, sys

root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "corpus")

def out(target, name, data):
    d = os.path.join(root, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())

# ---- OBJ
out("obj_load", "tri.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
out("obj_load", "quad_uv_n.obj",
    "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
    "vn 0 0 1\nusemtl a\nf 1/1/1 2/2/1 3/3/1 4/4/1\n")
out("obj_load", "l_shape.obj",
    "v 0 0 0\nv 2 0 0\nv 2 1 0\nv 1 1 0\nv 1 2 0\nv 0 2 0\nf 1 2 3 4 5 6\n")
out("obj_load", "star.obj",
    "v 0 3 0\nv 1 1 0\nv 3 1 0\nv 1.5 -0.5 0\nv 2 -3 0\nv 0 -1.5 0\nv -2 -3 0\n"
    "v -1.5 -0.5 0\nv -3 1 0\nv -1 1 0\nf 1 10 9 8 7 6 5 4 3 2\n")
out("obj_load", "bowtie_nonplanar.obj",
    "v 0 0 0\nv 1 1 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 4\nv 0 0 1\nv 1 0 0.2\nv 1 1 1\nv 0 1 0\n"
    "f -4 -3 -2 -1\nf 1 2 1 3\n")
out("obj_load", "colors_groups.obj",
    "o a\ng b\ns 1\nv 1e7 -1e7 3e6 1 0 0\nv 1e7 -1e7 3.001e6 0 1 0\nv 1e7 -0.999e7 3e6\n"
    "f 1// 2// 3//\nf -3 -2 -1\nl 1 2\np 1\n")

# ---- PLY
def ply_header(fmt, nv, nf, vprops, flist="uchar int"):
    h = f"ply\nformat {fmt} 1.0\ncomment TextureFile t.png\nelement vertex {nv}\n"
    h += "".join(f"property {t} {n}\n" for t, n in vprops)
    h += f"element face {nf}\nproperty list {flist} vertex_indices\nend_header\n"
    return h
quad = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0.5, 0.5, 0.5)]
cols = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255), (10, 20, 30)]
faces = [[0, 1, 2, 3], [0, 1, 4], [3, 2, 4, 1, 0]]
vp = [("float", "x"), ("float", "y"), ("float", "z"), ("float", "nx"), ("float", "ny"),
      ("float", "nz"), ("float", "u"), ("float", "v"), ("uchar", "red"), ("uchar", "green"),
      ("uchar", "blue"), ("uchar", "alpha")]
body = "".join(f"{p[0]} {p[1]} {p[2]} 0 0 1 {p[0]} {p[1]} {c[0]} {c[1]} {c[2]} 255\n"
               for p, c in zip(quad, cols))
body += "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)
out("ply_load", "ascii.ply", ply_header("ascii", 5, 3, vp) + body)
for fmt, e in (("binary_little_endian", "<"), ("binary_big_endian", ">")):
    dp = [("double", "x"), ("double", "y"), ("double", "z"), ("ushort", "red"),
          ("ushort", "green"), ("ushort", "blue"), ("float", "quality")]
    b = ply_header(fmt, 5, 3, dp, "uchar uint").encode()
    for p, c in zip(quad, cols):
        b += struct.pack(e + "dddHHHf", *(x + 1e7 for x in p), *(v * 257 for v in c), 1.0)
    for f in faces:
        b += struct.pack(e + "B" + "I" * len(f), len(f), *f)
    out("ply_load", f"{fmt}.ply", b)
fp = [("float", "x"), ("float", "y"), ("float", "z"), ("float", "r"), ("float", "g"),
      ("float", "b")]
out("ply_load", "float_colors.ply",
    ply_header("ascii", 3, 1, fp).replace("property float r", "property float red")
    .replace("property float g\n", "property float green\n")
    .replace("property float b\n", "property float blue\n")
    + "0 0 0 1 0 0\n1 0 0 0 1 0\n0 1 0 0 0 1\n3 0 1 2\n")

# ---- glTF
def gltf_doc(extra_attrs=None, mode=None, color=None, ktt=False, glb=False):
    pos = struct.pack("<12f", 0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0)
    uv = struct.pack("<8f", 0, 0, 1, 0, 1, 1, 0, 1)
    idx = struct.pack("<6H", 0, 1, 2, 0, 2, 3)
    buf = pos + uv + idx
    views = [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
             {"buffer": 0, "byteOffset": 48, "byteLength": 32},
             {"buffer": 0, "byteOffset": 80, "byteLength": 12}]
    acc = [{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
            "min": [0, 0, 0], "max": [1, 1, 0]},
           {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
           {"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}]
    attrs = {"POSITION": 0, "TEXCOORD_0": 1}
    if color:
        ct, n, norm, data = color
        while len(buf) % 4:
            buf += b"\0"
        views.append({"buffer": 0, "byteOffset": len(buf), "byteLength": len(data)})
        a = {"bufferView": len(views) - 1, "componentType": ct, "count": 4, "type": n}
        if norm:
            a["normalized"] = True
        acc.append(a)
        attrs["COLOR_0"] = len(acc) - 1
        buf += data
    prim = {"attributes": attrs, "indices": 2, "material": 0}
    if mode is not None:
        prim["mode"] = mode
    info = {"index": 0}
    if ktt:
        info["extensions"] = {"KHR_texture_transform": {"offset": [0.5, 0], "rotation": 0.3,
                                                        "scale": [2, 2], "texCoord": 0}}
    png = bytes.fromhex("89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
                        "0000000d49444154789c63f8cfc0f01f0005000201d0a3b1b70000000049454e44ae426082")
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "translation": [1e7, 0, 0], "scale": [1, 1, -1]}],
           "meshes": [{"primitives": [prim]}],
           "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 0.5, 0.5, 1],
                                                   "baseColorTexture": info}}],
           "textures": [{"source": 0, "sampler": 0}],
           "samplers": [{"wrapS": 33071, "wrapT": 33648}],
           "images": [{"uri": "data:image/png;base64," + base64.b64encode(png).decode()}],
           "bufferViews": views, "accessors": acc,
           "buffers": [{"byteLength": len(buf)}]}
    if ktt:
        doc["extensionsUsed"] = ["KHR_texture_transform"]
    if not glb:
        doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                    + base64.b64encode(buf).decode())
        return json.dumps(doc).encode()
    j = json.dumps(doc).encode()
    while len(j) % 4:
        j += b" "
    while len(buf) % 4:
        buf += b"\0"
    total = 12 + 8 + len(j) + 8 + len(buf)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(j), b"JSON") + j
            + struct.pack("<I4s", len(buf), b"BIN\0") + buf)
out("gltf_load", "quad.gltf", gltf_doc())
out("gltf_load", "quad.glb", gltf_doc(glb=True))
out("gltf_load", "fan_ktt.glb", gltf_doc(mode=6, ktt=True, glb=True))
out("gltf_load", "strip.gltf", gltf_doc(mode=5))
out("gltf_load", "color_f32.glb",
    gltf_doc(color=(5126, "VEC4", False, struct.pack("<16f", *([1, 0, 0, 1] * 4))), glb=True))
out("gltf_load", "color_u8.glb",
    gltf_doc(color=(5121, "VEC3", True, bytes([255, 0, 0, 0, 0, 255, 0, 0, 0, 0, 255, 0,
                                                  9, 9, 9, 0])), glb=True))
out("gltf_load", "color_u16.gltf",
    gltf_doc(color=(5123, "VEC4", True, struct.pack("<16H", *([65535, 0, 0, 65535] * 4)))))
print("seeds written under", root)
