#!/usr/bin/env python3
"""Writes the small PLY, PTS and delimited-text samples in tests/data/formats/ with independent
tools (plyfile, numpy), for the cases no public sample covers, and samples.json with what each
file holds: the point count and the bounding box as read back by plyfile or numpy.loadtxt from
the written file.

Run: python3 tests/data/make_format_samples.py   (makes tests/data/.venv on first use)
Same seed, same files: re-running reproduces them byte for byte.
"""

import json
import os
import subprocess
import sys
import venv

HERE = os.path.dirname(os.path.abspath(__file__))
VENV = os.path.join(HERE, ".venv")
OUT = os.path.join(HERE, "formats")


def ensure_venv():
    """Re-runs this script inside tests/data/.venv with plyfile and numpy installed."""
    py = os.path.join(VENV, "bin", "python")
    if os.path.realpath(sys.prefix) == os.path.realpath(VENV):
        return
    if not os.path.exists(py):
        venv.create(VENV, with_pip=True)
        subprocess.check_call([py, "-m", "pip", "install", "--quiet", "numpy", "plyfile"])
    os.execv(py, [py, os.path.abspath(__file__)] + sys.argv[1:])


def main():
    import numpy as np
    from plyfile import PlyData, PlyElement

    os.makedirs(OUT, exist_ok=True)
    rng = np.random.default_rng(20240607)
    manifest = {}

    def points(n, scale=50.0, offset=(1000.0, 2000.0, 300.0)):
        return rng.uniform(-scale, scale, size=(n, 3)) + np.array(offset)

    def record_ply(name, note):
        ply = PlyData.read(os.path.join(OUT, name))
        v = ply["vertex"]
        xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
        manifest[name] = {
            "format": "ply",
            "points": int(len(xyz)),
            "min": xyz.min(axis=0).tolist(),
            "max": xyz.max(axis=0).tolist(),
            "note": note,
        }

    def faces(n_faces, n_vertices, dtype="i4"):
        idx = rng.integers(0, n_vertices, size=(n_faces, 3))
        f = np.empty(n_faces, dtype=[("vertex_indices", "O")])
        f["vertex_indices"] = [np.array(r, dtype=dtype) for r in idx]
        return f

    # Big-endian double with extra properties and faces after the vertices.
    n = 200
    p = points(n)
    v = np.empty(n, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("nx", ">f4"), ("red", "u1")])
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    v["nx"] = rng.uniform(-1, 1, n)
    v["red"] = rng.integers(0, 255, n)
    PlyData(
        [PlyElement.describe(v, "vertex"), PlyElement.describe(faces(50, n), "face")],
        byte_order=">",
    ).write(os.path.join(OUT, "be_double_faces.ply"))
    record_ply("be_double_faces.ply", "binary_big_endian, double xyz, extra props, faces after")

    # Big-endian float, faces (with lists) stored before the vertices.
    n = 150
    p = points(n)
    v = np.empty(n, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    PlyData(
        [PlyElement.describe(faces(40, n), "face"), PlyElement.describe(v, "vertex")],
        byte_order=">",
    ).write(os.path.join(OUT, "be_float_faces_first.ply"))
    record_ply("be_float_faces_first.ply", "binary_big_endian, float xyz, faces before vertices")

    # Little-endian, properties in another order, with a list inside the vertex element.
    n = 120
    p = points(n, 5.0, (0.0, 0.0, 0.0))
    v = np.empty(n, dtype=[("z", "<f4"), ("intensity", "<u2"), ("nbrs", "O"), ("y", "<f8"), ("x", "<f4")])
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    v["intensity"] = rng.integers(0, 65535, n)
    v["nbrs"] = [np.arange(k % 4, dtype="u1") for k in range(n)]
    PlyData([PlyElement.describe(v, "vertex")], byte_order="<").write(
        os.path.join(OUT, "le_zyx_vertex_list.ply")
    )
    record_ply("le_zyx_vertex_list.ply", "binary_little_endian, z/y/x order, list in vertex")

    # ASCII with normals and faces.
    n = 100
    p = points(n)
    v = np.empty(n, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")])
    v["x"], v["y"], v["z"] = p[:, 0], p[:, 1], p[:, 2]
    v["nx"], v["ny"], v["nz"] = 0.0, 0.0, 1.0
    PlyData(
        [PlyElement.describe(v, "vertex"), PlyElement.describe(faces(30, n), "face")],
        text=True,
    ).write(os.path.join(OUT, "ascii_normals_faces.ply"))
    record_ply("ascii_normals_faces.ply", "ascii, double xyz, normals, faces")

    def record_text(name, fmt, columns, note, skiprows=0, delimiter=None):
        xyz = np.loadtxt(
            os.path.join(OUT, name),
            delimiter=delimiter,
            skiprows=skiprows,
            usecols=columns,
            comments=["#", "//"],
            ndmin=2,
        )
        manifest[name] = {
            "format": fmt,
            "points": int(len(xyz)),
            "min": xyz.min(axis=0).tolist(),
            "max": xyz.max(axis=0).tolist(),
            "note": note,
        }

    # Semicolon CSV with a quoted header and CRLF line ends (spreadsheet export).
    n = 200
    p = points(n)
    cols = np.column_stack([p, rng.integers(0, 255, n)])
    np.savetxt(
        os.path.join(OUT, "semicolon_header_crlf.csv"),
        cols,
        fmt=["%.4f", "%.4f", "%.4f", "%d"],
        delimiter=";",
        header='"X";"Y";"Z";"Intensity"',
        comments="",
        newline="\r\n",
    )
    record_text("semicolon_header_crlf.csv", "xyz", (0, 1, 2), "semicolon, quoted header, CRLF", 1, ";")

    # RiSCAN-style export: `ID X Y Z Range Theta Phi`, space separated.
    n = 180
    p = points(n, 20.0, (0.0, 0.0, 0.0))
    rng_ = np.linalg.norm(p, axis=1)
    cols = np.column_stack([np.arange(n), p, rng_, np.arctan2(p[:, 1], p[:, 0]), np.arccos(p[:, 2] / rng_)])
    np.savetxt(
        os.path.join(OUT, "riscan_id_xyz.txt"),
        cols,
        fmt=["%d", "%.4f", "%.4f", "%.4f", "%.4f", "%.6f", "%.6f"],
        header="ID X Y Z Range Theta Phi",
        comments="",
    )
    record_text("riscan_id_xyz.txt", "xyz", (1, 2, 3), "RiSCAN header, x/y/z in columns 2-4", 1)

    # Tab separated, no header, with a comment line and blank lines.
    n = 150
    p = points(n)
    path = os.path.join(OUT, "tab_comments.txt")
    with open(path, "w") as f:
        f.write("# exported points\n\n")
        for i, r in enumerate(p):
            f.write("%.4f\t%.4f\t%.4f\t%d\n" % (r[0], r[1], r[2], i))
            if i == 70:
                f.write("// a comment in the middle\n\n")
    record_text("tab_comments.txt", "xyz", (0, 1, 2), "tabs, comments, blank lines")

    # Comma + space CSV whose header puts the coordinates in another order.
    n = 160
    p = points(n)
    cols = np.column_stack([rng.integers(0, 255, n), p[:, 2], p[:, 0], p[:, 1]])
    np.savetxt(
        os.path.join(OUT, "comma_space_reordered.csv"),
        cols,
        fmt=["%d", "%.4f", "%.4f", "%.4f"],
        delimiter=", ",
        header="intensity, z, x, y",
        comments="",
    )
    record_text("comma_space_reordered.csv", "xyz", (2, 3, 1), "comma+space, header z,x,y order", 1, ",")

    # CloudCompare-style `//X Y Z R G B` comment header.
    n = 120
    p = points(n)
    cols = np.column_stack([p, rng.integers(0, 255, (n, 3))])
    np.savetxt(
        os.path.join(OUT, "cloudcompare_comment_header.xyz"),
        cols,
        fmt=["%.6f", "%.6f", "%.6f", "%d", "%d", "%d"],
        header="//X Y Z R G B",
        comments="",
    )
    record_text("cloudcompare_comment_header.xyz", "xyz", (0, 1, 2), "//X Y Z R G B header", 1)

    # PTS with two blocks (two scans): x y z i r g b, then x y z i.
    a = points(130)
    b = points(90, 10.0, (0.0, 0.0, 0.0))
    path = os.path.join(OUT, "two_blocks.pts")
    with open(path, "w") as f:
        f.write("%d\n" % len(a))
        for r in a:
            f.write("%.6f %.6f %.6f %d %d %d %d\n" % (r[0], r[1], r[2], rng.integers(-2048, 2047), 10, 20, 30))
        f.write("%d\n" % len(b))
        for r in b:
            f.write("%.6f %.6f %.6f %d\n" % (r[0], r[1], r[2], rng.integers(-2048, 2047)))
    with open(path) as f:
        lines = [line.split() for line in f]
    blocks, i = [], 0
    while i < len(lines):
        count = int(lines[i][0])
        blocks.append(np.array([[float(t) for t in line[:3]] for line in lines[i + 1 : i + 1 + count]]))
        i += 1 + count
    allp = np.vstack(blocks)
    manifest["two_blocks.pts"] = {
        "format": "pts",
        "points": int(len(allp)),
        "scans": [int(len(bl)) for bl in blocks],
        "min": allp.min(axis=0).tolist(),
        "max": allp.max(axis=0).tolist(),
        "note": "two blocks: 7 then 4 fields",
    }

    with open(os.path.join(OUT, "samples.json"), "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
        f.write("\n")
    print("wrote %d samples to %s" % (len(manifest), OUT))


if __name__ == "__main__":
    ensure_venv()
    main()
