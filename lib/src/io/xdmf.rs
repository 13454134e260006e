//! XDMF 3 sidecars: light XML that points into an HDF5 file so ParaView or
//! VisIt open voxsim meshes directly (Xdmf3 reader). The hexahedron corner
//! order of XDMF is the same as VTK_HEXAHEDRON, which the hierarchy uses.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, Result};

use super::AtomicOutput;
use crate::model::Hierarchy;

/// The sidecar path of an HDF5 file: same name with extension `.xmf`.
pub fn sidecar_path(h5: &Path) -> PathBuf {
    h5.with_extension("xmf")
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn data_item(
    out: &mut String,
    indent: &str,
    dims: &str,
    number: &str,
    precision: usize,
    file: &str,
    path: &str,
) {
    let _ = writeln!(
        out,
        "{indent}<DataItem Dimensions=\"{dims}\" NumberType=\"{number}\" Precision=\"{precision}\" Format=\"HDF\">{}:{path}</DataItem>",
        escape(file)
    );
}

/// XDMF text for a hierarchy stored in `h5_name` (a path relative to the
/// sidecar, normally just the file name): one hexahedral grid per level in a
/// spatial collection, the fixed/loaded node sets as 0/1 point attributes,
/// intensity and material as cell attributes.
pub fn hierarchy_xml(h: &Hierarchy, h5_name: &str) -> String {
    let mut x = String::new();
    x.push_str("<?xml version=\"1.0\" ?>\n");
    x.push_str("<Xdmf xmlns:xi=\"http://www.w3.org/2001/XInclude\" Version=\"3.0\">\n");
    x.push_str("  <Domain>\n");
    x.push_str(
        "    <Grid Name=\"hierarchy\" GridType=\"Collection\" CollectionType=\"Spatial\">\n",
    );
    for l in &h.levels {
        let (e, n) = (l.elements.len(), l.nodes.len());
        let base = format!("/levels/{}", l.scale);
        let _ = writeln!(
            x,
            "      <Grid Name=\"level_{}\" GridType=\"Uniform\">",
            l.scale
        );
        let _ = writeln!(
            x,
            "        <Topology TopologyType=\"Hexahedron\" NumberOfElements=\"{e}\" NodesPerElement=\"8\">"
        );
        data_item(
            &mut x,
            "          ",
            &format!("{e} 8"),
            "UInt",
            4,
            h5_name,
            &format!("{base}/elements"),
        );
        x.push_str("        </Topology>\n");
        x.push_str("        <Geometry GeometryType=\"XYZ\">\n");
        data_item(
            &mut x,
            "          ",
            &format!("{n} 3"),
            "Float",
            8,
            h5_name,
            &format!("{base}/nodes"),
        );
        x.push_str("        </Geometry>\n");
        for (name, center, dims, number, prec, ds) in [
            ("intensity", "Cell", e, "Float", 4, "intensity"),
            ("material", "Cell", e, "UChar", 1, "material"),
            ("fixed", "Node", n, "UChar", 1, "fixed_mask"),
            ("loaded", "Node", n, "UChar", 1, "loaded_mask"),
        ] {
            let _ = writeln!(
                x,
                "        <Attribute Name=\"{name}\" AttributeType=\"Scalar\" Center=\"{center}\">"
            );
            data_item(
                &mut x,
                "          ",
                &dims.to_string(),
                number,
                prec,
                h5_name,
                &format!("{base}/{ds}"),
            );
            x.push_str("        </Attribute>\n");
        }
        x.push_str("      </Grid>\n");
    }
    x.push_str("    </Grid>\n");
    x.push_str("  </Domain>\n");
    x.push_str("</Xdmf>\n");
    x
}

/// Write the sidecar of the hierarchy file `h5` (atomically) and return its
/// path. The XML refers to the HDF5 file by its bare name, so the pair can
/// be moved together.
pub fn write_hierarchy(h5: &Path, h: &Hierarchy) -> Result<PathBuf> {
    let dest = sidecar_path(h5);
    let name = h5
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "hierarchy.h5".to_string());
    let out = AtomicOutput::new(&dest)?;
    std::fs::write(out.path(), hierarchy_xml(h, &name))
        .with_context(|| format!("{}: cannot write XDMF sidecar", dest.display()))?;
    out.commit()?;
    Ok(dest)
}

/// Remove the sidecar of `h5` left by an earlier run (when this run writes
/// none, an old one would describe another file).
pub fn remove_hierarchy_sidecar(h5: &Path) -> Result<()> {
    let p = sidecar_path(h5);
    match std::fs::remove_file(&p) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            anyhow::bail!("{}: cannot remove stale sidecar: {e}", p.display())
        }
        _ => Ok(()),
    }
}
