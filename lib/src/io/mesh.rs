//! Triangle mesh files: Wavefront OBJ (read/write), STL (ASCII and binary,
//! read) and PLY (ASCII and binary, read, through the `ply-rs-bw` crate).
//! Coordinates are taken as metres (times `scale`).

use std::io::Write as _;
use std::path::Path;

use anyhow::{anyhow, bail, Context as _, Result};

use super::AtomicOutput;
use crate::phantom::Mesh;

/// Read an OBJ, STL or PLY mesh (by extension; STL binary/ASCII by content),
/// multiplying coordinates by `scale`, then check it.
pub fn read(path: &Path, scale: f64) -> Result<Mesh> {
    let bytes =
        std::fs::read(path).with_context(|| format!("{}: cannot read mesh", path.display()))?;
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let mut mesh = match ext.as_str() {
        "obj" => parse_obj(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?,
        "stl" => parse_stl(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?,
        "ply" => parse_ply(&bytes).map_err(|e| anyhow!("{}: {e}", path.display()))?,
        other => bail!(
            "{}: unknown mesh extension \"{other}\" (expected .obj, .stl or .ply)",
            path.display()
        ),
    };
    for v in &mut mesh.vertices {
        v.iter_mut().for_each(|c| *c *= scale);
    }
    crate::voxelize::validate(&mesh).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(mesh)
}

/// Parse OBJ text: `v x y z` and `f a b c ...` (1-based or negative
/// indices, `a/t/n` forms; polygons are fan-triangulated).
pub fn parse_obj(bytes: &[u8]) -> Result<Mesh> {
    let text = std::str::from_utf8(bytes).map_err(|_| anyhow!("not a text OBJ file"))?;
    let mut m = Mesh::default();
    for (ln, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("v") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|t| t.parse::<f64>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| anyhow!("line {}: bad vertex \"{line}\"", ln + 1))?;
                if c.len() != 3 {
                    bail!("line {}: vertex needs 3 coordinates: \"{line}\"", ln + 1);
                }
                m.vertices.push([c[0], c[1], c[2]]);
            }
            Some("f") => {
                let mut idx = Vec::new();
                for tok in it {
                    let first = tok.split('/').next().unwrap_or("");
                    let i: i64 = first
                        .parse()
                        .map_err(|_| anyhow!("line {}: bad face index \"{tok}\"", ln + 1))?;
                    let n = m.vertices.len() as i64;
                    let k = if i > 0 { i - 1 } else { n + i };
                    if i == 0 || k < 0 || k >= n {
                        bail!(
                            "line {}: face index {i} out of range (vertices so far: {n})",
                            ln + 1
                        );
                    }
                    idx.push(k as u32);
                }
                if idx.len() < 3 {
                    bail!("line {}: a face needs at least 3 vertices", ln + 1);
                }
                for w in 1..idx.len() - 1 {
                    m.triangles.push([idx[0], idx[w], idx[w + 1]]);
                }
            }
            _ => {}
        }
    }
    Ok(m)
}

/// Parse STL, binary when the size matches the triangle count in the
/// header, else ASCII. Vertices are not welded (the inside test needs no
/// connectivity).
pub fn parse_stl(bytes: &[u8]) -> Result<Mesh> {
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if bytes.len() == 84 + 50 * n {
            let mut m = Mesh::default();
            for t in 0..n {
                let rec = &bytes[84 + 50 * t..84 + 50 * (t + 1)];
                let f = |k: usize| {
                    f32::from_le_bytes([rec[k], rec[k + 1], rec[k + 2], rec[k + 3]]) as f64
                };
                let base = m.vertices.len() as u32;
                for v in 0..3 {
                    let o = 12 + 12 * v;
                    m.vertices.push([f(o), f(o + 4), f(o + 8)]);
                }
                m.triangles.push([base, base + 1, base + 2]);
            }
            return Ok(m);
        }
    }
    let text = std::str::from_utf8(bytes).map_err(|_| {
        anyhow!(
            "not a valid STL file (binary size does not match its triangle count, and not ASCII)"
        )
    })?;
    if !text.trim_start().starts_with("solid") {
        bail!("not a valid STL file (binary size does not match its triangle count, and no ASCII \"solid\" header)");
    }
    let mut m = Mesh::default();
    let mut pending: Vec<u32> = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        match it.next() {
            Some("vertex") => {
                let c: Vec<f64> = it
                    .take(3)
                    .map(|t| t.parse::<f64>())
                    .collect::<std::result::Result<_, _>>()
                    .map_err(|_| anyhow!("line {}: bad vertex \"{}\"", ln + 1, line.trim()))?;
                if c.len() != 3 {
                    bail!("line {}: vertex needs 3 coordinates", ln + 1);
                }
                pending.push(m.vertices.len() as u32);
                m.vertices.push([c[0], c[1], c[2]]);
            }
            Some("endfacet") => {
                if pending.len() != 3 {
                    bail!(
                        "line {}: facet has {} vertices, expected 3",
                        ln + 1,
                        pending.len()
                    );
                }
                m.triangles.push([pending[0], pending[1], pending[2]]);
                pending.clear();
            }
            _ => {}
        }
    }
    Ok(m)
}

/// Parse PLY (ASCII, binary little or big endian): the `vertex` element's
/// x, y, z and the `face` element's `vertex_indices` (or `vertex_index`)
/// lists, polygons fan-triangulated; other elements and properties are
/// ignored.
pub fn parse_ply(bytes: &[u8]) -> Result<Mesh> {
    use ply_rs_bw::ply::{DefaultElement, Property};
    let parser = ply_rs_bw::parser::Parser::<DefaultElement>::new();
    let ply = parser
        .read_ply(&mut std::io::Cursor::new(bytes))
        .map_err(|e| {
            let text = e.to_string();
            let one_line: Vec<&str> = text.lines().map(str::trim).collect();
            anyhow!("not a valid PLY file: {}", one_line.join("; "))
        })?;
    let scalar = |p: &Property| -> Option<f64> {
        Some(match *p {
            Property::Char(v) => v as f64,
            Property::UChar(v) => v as f64,
            Property::Short(v) => v as f64,
            Property::UShort(v) => v as f64,
            Property::Int(v) => v as f64,
            Property::UInt(v) => v as f64,
            Property::Float(v) => v as f64,
            Property::Double(v) => v,
            _ => return None,
        })
    };
    let index_list = |p: &Property| -> Option<Vec<i64>> {
        Some(match p {
            Property::ListChar(v) => v.iter().map(|&i| i as i64).collect(),
            Property::ListUChar(v) => v.iter().map(|&i| i as i64).collect(),
            Property::ListShort(v) => v.iter().map(|&i| i as i64).collect(),
            Property::ListUShort(v) => v.iter().map(|&i| i as i64).collect(),
            Property::ListInt(v) => v.iter().map(|&i| i as i64).collect(),
            Property::ListUInt(v) => v.iter().map(|&i| i as i64).collect(),
            _ => return None,
        })
    };
    let Some(vertices) = ply.payload.get("vertex") else {
        bail!("no \"vertex\" element");
    };
    let mut m = Mesh::default();
    for (i, v) in vertices.iter().enumerate() {
        let c = |k: &str| {
            v.get(k)
                .and_then(scalar)
                .ok_or_else(|| anyhow!("vertex {i}: no numeric property \"{k}\""))
        };
        m.vertices.push([c("x")?, c("y")?, c("z")?]);
    }
    let n = m.vertices.len() as i64;
    for (f, face) in ply.payload.get("face").into_iter().flatten().enumerate() {
        let idx = face
            .get("vertex_indices")
            .or_else(|| face.get("vertex_index"))
            .and_then(index_list)
            .ok_or_else(|| anyhow!("face {f}: no integer list \"vertex_indices\""))?;
        if idx.len() < 3 {
            bail!(
                "face {f}: a face needs at least 3 vertices, found {}",
                idx.len()
            );
        }
        if let Some(&bad) = idx.iter().find(|&&i| i < 0 || i >= n) {
            bail!("face {f}: vertex index {bad} out of range ({n} vertices)");
        }
        for w in 1..idx.len() - 1 {
            m.triangles
                .push([idx[0] as u32, idx[w] as u32, idx[w + 1] as u32]);
        }
    }
    Ok(m)
}

/// Write a mesh as OBJ (atomically).
pub fn write_obj(path: &Path, mesh: &Mesh, comment: &str) -> Result<()> {
    let out = AtomicOutput::new(path)?;
    let mut s = String::new();
    for line in comment.lines() {
        s.push_str(&format!("# {line}\n"));
    }
    for v in &mesh.vertices {
        s.push_str(&format!("v {} {} {}\n", v[0], v[1], v[2]));
    }
    for t in &mesh.triangles {
        s.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
    }
    let mut f = std::fs::File::create(out.path())
        .with_context(|| format!("{}: cannot create", path.display()))?;
    f.write_all(s.as_bytes())
        .with_context(|| format!("{}: write failed", path.display()))?;
    drop(f);
    out.commit()
}

/// PLY bytes of a mesh, ASCII or binary little endian (float vertices,
/// uchar/int index lists; for tests and conversions).
pub fn ply_bytes(mesh: &Mesh, binary: bool) -> Vec<u8> {
    let format = if binary {
        "binary_little_endian"
    } else {
        "ascii"
    };
    let mut out = format!(
        "ply\nformat {format} 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.triangles.len()
    )
    .into_bytes();
    for v in &mesh.vertices {
        let v = v.map(|c| c as f32);
        if binary {
            v.iter().for_each(|c| out.extend(c.to_le_bytes()));
        } else {
            out.extend(format!("{} {} {}\n", v[0], v[1], v[2]).bytes());
        }
    }
    for tri in &mesh.triangles {
        if binary {
            out.push(3);
            tri.iter()
                .for_each(|&i| out.extend((i as i32).to_le_bytes()));
        } else {
            out.extend(format!("3 {} {} {}\n", tri[0], tri[1], tri[2]).bytes());
        }
    }
    out
}

/// Binary STL bytes of a mesh (for tests and conversions).
pub fn stl_binary(mesh: &Mesh) -> Vec<u8> {
    let mut b = vec![0u8; 80];
    b.extend_from_slice(&(mesh.triangles.len() as u32).to_le_bytes());
    for t in &mesh.triangles {
        b.extend_from_slice(&[0u8; 12]);
        for &i in t {
            for c in mesh.vertices[i as usize] {
                b.extend_from_slice(&(c as f32).to_le_bytes());
            }
        }
        b.extend_from_slice(&[0, 0]);
    }
    b
}

/// ASCII STL text of a mesh.
pub fn stl_ascii(mesh: &Mesh) -> String {
    let mut s = String::from("solid mesh\n");
    for t in &mesh.triangles {
        s.push_str("facet normal 0 0 0\nouter loop\n");
        for &i in t {
            let v = mesh.vertices[i as usize];
            s.push_str(&format!("vertex {} {} {}\n", v[0], v[1], v[2]));
        }
        s.push_str("endloop\nendfacet\n");
    }
    s.push_str("endsolid mesh\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obj_and_stl_round_trip() {
        let chair = crate::phantom::chair();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.obj");
        write_obj(&p, &chair, "chair").unwrap();
        assert_eq!(read(&p, 1.0).unwrap(), chair);
        let vol = crate::voxelize::mesh_volume(&chair);
        for (name, bytes) in [
            ("b.stl", stl_binary(&chair)),
            ("a.stl", stl_ascii(&chair).into_bytes()),
        ] {
            let q = dir.path().join(name);
            std::fs::write(&q, bytes).unwrap();
            let m = read(&q, 1.0).unwrap();
            assert_eq!(m.triangles.len(), chair.triangles.len());
            assert!((crate::voxelize::mesh_volume(&m) - vol).abs() < 1e-6 * vol);
        }
    }

    #[test]
    fn ply_ascii_and_binary_read_the_same_mesh() {
        let chair = crate::phantom::chair();
        let vol = crate::voxelize::mesh_volume(&chair);
        let dir = tempfile::tempdir().unwrap();
        for binary in [false, true] {
            let p = dir.path().join(if binary { "b.ply" } else { "a.ply" });
            std::fs::write(&p, ply_bytes(&chair, binary)).unwrap();
            let m = read(&p, 1.0).unwrap();
            assert_eq!(m.triangles, chair.triangles, "binary {binary}");
            // f32 coordinates: the volume to f32 rounding.
            assert!((crate::voxelize::mesh_volume(&m) - vol).abs() < 1e-5 * vol);
        }
        // A quad is fan-triangulated; other properties are ignored.
        let quad = b"ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face 1\nproperty list uchar uint vertex_index\nend_header\n0 0 0 5\n1 0 0 5\n1 1 0 5\n0 1 0 5\n4 0 1 2 3\n";
        assert_eq!(
            parse_ply(quad).unwrap().triangles,
            vec![[0, 1, 2], [0, 2, 3]]
        );
        let bad_index = String::from_utf8_lossy(quad).replace("4 0 1 2 3", "3 0 1 9");
        let e = parse_ply(bad_index.as_bytes()).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
        let e = parse_ply(
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\nabc\n",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("not a valid PLY file") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn obj_polygons_and_negative_indices() {
        let m = parse_obj(b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3/1 -2//2 -1\n").unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(parse_obj(b"v 0 0 0\nf 1 2 3\n")
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        assert!(parse_stl(b"garbage").is_err());
    }
}
