//! Triangle mesh files: Wavefront OBJ (read/write) and STL (ASCII and
//! binary, read). Coordinates are taken as metres (times `scale`).

use std::io::Write as _;
use std::path::Path;

use anyhow::{anyhow, bail, Context as _, Result};

use super::AtomicOutput;
use crate::phantom::Mesh;

/// Read an OBJ or STL mesh (by extension; STL binary/ASCII by content),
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
        other => bail!(
            "{}: unknown mesh extension \"{other}\" (expected .obj or .stl)",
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
