//! vx-pyramid: counts, node sets, connectivity, the XDMF sidecar, bad input.

use std::path::Path;

use ndarray::Array3;
use voxsim::io::{self, Provenance};
use voxsim::model::Labels;

use crate::util::*;

const SPACING: [f64; 3] = [0.5e-3, 0.5e-3, 1.0e-3];
const ORIGIN: [f64; 3] = [0.0, 0.01, -0.02];

/// Write a voxsim/labels file holding `mask` ([z][y][x]).
fn write_labels(path: &Path, mask: &Array3<u8>) {
    let labels = Labels {
        intensity: mask.mapv(|m| 20.0f32 + 100.0 * m as f32),
        labels: mask.clone(),
        mask: mask.clone(),
        membership: None,
        bias_field: None,
        spacing: SPACING,
        origin: ORIGIN,
        affine: voxsim::geom::affine::grid(SPACING, ORIGIN),
        label_names: Vec::new(),
        thresholds: vec![],
        method: "test".into(),
    };
    io::labels::write(path, &labels, &Provenance::default()).unwrap();
}

/// Voxels [lo, lo+size) set in an (nx, ny, nz) grid.
fn block(dims: [usize; 3], lo: [usize; 3], size: [usize; 3]) -> Array3<u8> {
    Array3::from_shape_fn((dims[2], dims[1], dims[0]), |(k, j, i)| {
        let p = [i, j, k];
        (0..3).all(|a| p[a] >= lo[a] && p[a] < lo[a] + size[a]) as u8
    })
}

#[test]
fn box_levels_counts_and_sets() {
    let t = TestDir::new("pyramid-box");
    // 16 x 8 x 32 voxels: 8 mm x 4 mm x 32 mm, aligned to every level up to 8.
    write_labels(
        &t.join("box.h5"),
        &block([24, 16, 40], [8, 8, 0], [16, 8, 32]),
    );
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("box.h5"),
            "-o",
            &t.arg("h.h5"),
            "--levels",
            "8,1,2,4",
            "--fixed",
            "z<=-0.016",
            "--loaded",
            "top:long:0",
            "--region",
            "nodes",
        ],
    )
    .ok();
    let h = io::hierarchy::read(&t.join("h.h5")).unwrap();
    assert_eq!(
        h.levels.iter().map(|l| l.scale).collect::<Vec<_>>(),
        vec![1, 2, 4, 8]
    );
    for l in &h.levels {
        let s = l.scale as usize;
        let (a, b, c) = (16 / s, 8 / s, 32 / s);
        assert_eq!(l.voxels.len(), a * b * c, "level {s}");
        assert_eq!(l.nodes.len(), (a + 1) * (b + 1) * (c + 1), "level {s}");
        // z <= -16 mm: the lowest 4 mm of the box, same region at every level.
        assert_eq!(
            l.fixed_nodes.len(),
            (a + 1) * (b + 1) * (4 / s + 1),
            "level {s}"
        );
        assert!(l
            .fixed_nodes
            .iter()
            .all(|&n| l.nodes[n as usize][2] <= -0.016 + 1e-12));
        assert_eq!(l.loaded_nodes.len(), (a + 1) * (b + 1));
        assert_eq!(
            l.maps.len(),
            h.levels.iter().filter(|c| c.scale > l.scale).count()
        );
    }
    assert!(t.join("h.xmf").exists());
    assert!(leftovers(&t.path).is_empty());

    // The same selectors as faces (the default): the load's surface shares
    // sum to the top face's area, 8 mm x 4 mm, on every level, and the
    // support holds the bottom cap's nodes everywhere.
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("box.h5"),
            "-o",
            &t.arg("f.h5"),
            "--levels",
            "8,1,2,4",
            "--fixed",
            "z<=-0.016",
            "--loaded",
            "top:long:0",
        ],
    )
    .ok();
    let h = io::hierarchy::read(&t.join("f.h5")).unwrap();
    for l in &h.levels {
        let s = l.scale as usize;
        let area: f64 = l.load_weights.iter().sum();
        assert!((area - 32e-6).abs() <= 1e-12 * 32e-6, "level {s}: {area}");
        assert_eq!(
            l.loaded_nodes.len(),
            (16 / s + 1) * (8 / s + 1),
            "level {s}"
        );
        let cap = l
            .fixed_nodes
            .iter()
            .filter(|&&n| l.nodes[n as usize][2] == -0.02)
            .count();
        assert_eq!(cap, (16 / s + 1) * (8 / s + 1), "level {s}");
        assert!(l.fraction.iter().all(|&f| f == 1.0));
    }
    // Provenance: the command is in the history and the input is hashed.
    let prov = {
        io::open(&t.join("h.h5"), io::HIERARCHY)
            .unwrap()
            .provenance()
    };
    assert!(prov.history.last().unwrap().contains("vx-pyramid"));
    assert_eq!(prov.inputs.len(), 1);
    assert_eq!(
        prov.inputs[0].1,
        io::sha256_file(&t.join("box.h5")).unwrap()
    );
}

#[test]
fn same_bytes_for_any_thread_count() {
    let t = TestDir::new("pyramid-threads");
    let mut mask = block([20, 20, 20], [2, 3, 1], [15, 13, 17]);
    mask[[0, 0, 0]] = 1;
    write_labels(&t.join("in.h5"), &mask);
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("in.h5"),
            "-o",
            &t.arg("a.h5"),
            "--levels",
            "1,2,4",
            "--threads",
            "1",
        ],
    )
    .ok();
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("in.h5"),
            "-o",
            &t.arg("b.h5"),
            "--levels",
            "1,2,4",
            "--threads",
            "2",
        ],
    )
    .ok();
    let a = io::hierarchy::read(&t.join("a.h5")).unwrap();
    let b = io::hierarchy::read(&t.join("b.h5")).unwrap();
    assert_eq!(a, b);
}

#[test]
fn disconnected_pieces_dropped_with_warning_or_kept() {
    let t = TestDir::new("pyramid-pieces");
    let mut mask = block([16, 8, 8], [0, 0, 0], [4, 4, 4]);
    mask[[4, 4, 4]] = 1; // corner contact only
    mask[[6, 6, 10]] = 1; // isolated voxel
    write_labels(&t.join("in.h5"), &mask);
    let r = run(
        "vx-pyramid",
        &[&t.arg("in.h5"), "-o", &t.arg("a.h5"), "--levels", "1,2"],
    )
    .ok();
    assert!(
        r.stderr().contains("dropped 2 scan voxels"),
        "{}",
        r.stderr()
    );
    let a = io::hierarchy::read(&t.join("a.h5")).unwrap();
    assert_eq!(a.levels[0].voxels.len(), 64);
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("in.h5"),
            "-o",
            &t.arg("b.h5"),
            "--levels",
            "1",
            "--keep-all",
        ],
    )
    .ok();
    let b = io::hierarchy::read(&t.join("b.h5")).unwrap();
    assert_eq!(b.levels[0].voxels.len(), 66);
    assert_eq!(b.levels[0].nodes.len(), 125 + 7 + 8);
}

/// Find `name="value"` in an XML tag's text.
fn attr<'a>(node: roxmltree::Node<'a, 'a>, name: &str) -> &'a str {
    node.attribute(name)
        .unwrap_or_else(|| panic!("<{}> lacks {name}", node.tag_name().name()))
}

#[test]
fn xdmf_sidecar_matches_hdf5() {
    let t = TestDir::new("pyramid-xdmf");
    let mask = Array3::from_shape_fn((12, 14, 16), |(k, j, i)| {
        let d = [
            (i as f64 - 8.0) / 7.0,
            (j as f64 - 7.0) / 6.0,
            (k as f64 - 6.0) / 5.5,
        ];
        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= 1.0) as u8
    });
    write_labels(&t.join("in.h5"), &mask);
    run(
        "vx-pyramid",
        &[
            "-q",
            &t.arg("in.h5"),
            "-o",
            &t.arg("hier.h5"),
            "--levels",
            "1,2,4",
        ],
    )
    .ok();
    let h = io::hierarchy::read(&t.join("hier.h5")).unwrap();
    let text = std::fs::read_to_string(t.join("hier.xmf")).unwrap();
    let doc = roxmltree::Document::parse(&text).expect("well-formed XML");
    {
        let file = hdf5::File::open(t.join("hier.h5")).unwrap();
        let root = doc.root_element();
        assert_eq!(root.tag_name().name(), "Xdmf");
        let grids: Vec<_> = root
            .descendants()
            .filter(|n| n.has_tag_name("Grid") && n.attribute("GridType") == Some("Uniform"))
            .collect();
        assert_eq!(grids.len(), h.levels.len());
        for (g, level) in grids.iter().zip(&h.levels) {
            assert_eq!(attr(*g, "Name"), format!("level_{}", level.scale));
            let topo = g.children().find(|n| n.has_tag_name("Topology")).unwrap();
            assert_eq!(attr(topo, "TopologyType"), "Hexahedron");
            assert_eq!(
                attr(topo, "NumberOfElements").parse::<usize>().unwrap(),
                level.elements.len()
            );
            let mut centers = Vec::new();
            for item in g.descendants().filter(|n| n.has_tag_name("DataItem")) {
                let (fname, path) = item.text().unwrap().trim().split_once(':').unwrap();
                assert_eq!(fname, "hier.h5");
                let ds = file
                    .dataset(path)
                    .unwrap_or_else(|_| panic!("{path} missing"));
                let dims: Vec<usize> = attr(item, "Dimensions")
                    .split(' ')
                    .map(|d| d.parse().unwrap())
                    .collect();
                assert_eq!(dims, ds.shape(), "{path}");
                let size = ds.dtype().unwrap().size();
                assert_eq!(
                    attr(item, "Precision").parse::<usize>().unwrap(),
                    size,
                    "{path}"
                );
                let parent = item.parent_element().unwrap();
                if parent.has_tag_name("Attribute") {
                    let center = attr(parent, "Center");
                    let n = if center == "Node" {
                        level.nodes.len()
                    } else {
                        level.elements.len()
                    };
                    assert_eq!(dims[0], n, "{path}");
                    centers.push((attr(parent, "Name").to_string(), center.to_string()));
                }
            }
            assert!(centers.contains(&("fixed".into(), "Node".into())));
            assert!(centers.contains(&("loaded".into(), "Node".into())));
            assert!(centers.contains(&("intensity".into(), "Cell".into())));
            // The 0/1 node flags the viewer shows are exactly the node sets.
            let base = format!("levels/{}", level.scale);
            let flags: Vec<u8> = file
                .dataset(&format!("{base}/fixed_mask"))
                .unwrap()
                .read_raw()
                .unwrap();
            let set: Vec<u32> = (0..flags.len() as u32)
                .filter(|&n| flags[n as usize] == 1)
                .collect();
            assert_eq!(set, level.fixed_nodes);
            assert!(flags.iter().all(|&f| f <= 1));
        }
    };
}

#[test]
fn bad_input_one_line_errors() {
    let t = TestDir::new("pyramid-bad");
    write_labels(&t.join("empty.h5"), &Array3::zeros((4, 4, 4)));
    run("vx-pyramid", &[&t.arg("empty.h5"), "-o", &t.arg("o.h5")])
        .one_line_error(&["empty.h5", "mask is empty"]);
    write_labels(&t.join("small.h5"), &block([8, 8, 8], [0, 0, 0], [8, 8, 8]));
    run(
        "vx-pyramid",
        &[
            &t.arg("small.h5"),
            "-o",
            &t.arg("o.h5"),
            "--levels",
            "1,2,16",
        ],
    )
    .one_line_error(&["level 16", "coarser than the volume"]);
    run(
        "vx-pyramid",
        &[
            &t.arg("small.h5"),
            "-o",
            &t.arg("o.h5"),
            "--levels",
            "1,2",
            "--fixed",
            "z<-1",
        ],
    )
    .one_line_error(&["fixed", "z<-1", "selects no boundary face"]);
    run(
        "vx-pyramid",
        &[
            &t.arg("small.h5"),
            "-o",
            &t.arg("o.h5"),
            "--levels",
            "1,2",
            "--fixed",
            "z<-1",
            "--region",
            "nodes",
        ],
    )
    .one_line_error(&["level 1", "fixed", "z<-1", "selects no node"]);
    run(
        "vx-pyramid",
        &[&t.arg("small.h5"), "-o", &t.arg("o.h5"), "--fill", "0.5"],
    )
    .one_line_error(&["--fill", "--region nodes"]);
    run(
        "vx-pyramid",
        &[&t.arg("small.h5"), "-o", &t.arg("o.h5"), "--fixed", "q<1"],
    )
    .usage_error(&["--fixed", "q<1"]);
    run(
        "vx-pyramid",
        &[
            &t.arg("small.h5"),
            "-o",
            &t.arg("o.h5"),
            "--levels",
            "1,2",
            "--fill",
            "1.5",
        ],
    )
    .usage_error(&["--fill"]);
    std::fs::write(t.join("junk.h5"), b"not hdf5").unwrap();
    run("vx-pyramid", &[&t.arg("junk.h5"), "-o", &t.arg("o.h5")])
        .one_line_error(&["junk.h5", "HDF5"]);
    run("vx-pyramid", &[&t.arg("small.h5")]).fails_with(2);
    assert!(!t.join("o.h5").exists() && !t.join("o.xmf").exists());
    assert!(leftovers(&t.path).is_empty());
}

#[test]
fn coarse_materials_keep_the_scan_mass_and_galerkin_needs_the_scan_level() {
    // A slanted slab: coarse voxels of level 2 are partly filled.
    let t = TestDir::new("pyramid-coarse-material");
    let mask = Array3::from_shape_fn((12, 8, 8), |(k, j, i)| (i + j + k < 14 && k >= 1) as u8);
    write_labels(&t.join("l.h5"), &mask);
    let scan_mass =
        mask.iter().filter(|&&m| m != 0).count() as f64 * SPACING.iter().product::<f64>() * 1060.0;
    for (levels, h) in [("1,2", "with_scan.h5"), ("2", "coarse_only.h5")] {
        run(
            "vx-pyramid",
            &[&t.arg("l.h5"), "-o", &t.arg(h), "--levels", levels, "-q"],
        )
        .ok();
    }
    for rule in ["fraction", "galerkin"] {
        let out = format!("s_{rule}.h5");
        run(
            "vx-assemble",
            &[
                &t.arg("with_scan.h5"),
                "--level",
                "2",
                "--coarse-material",
                rule,
                "-o",
                &t.arg(&out),
                "-q",
            ],
        )
        .ok();
        let sys = io::system::read(&t.join(&out)).unwrap();
        let mass: f64 = sys.mass.iter().sum::<f64>() / 3.0;
        assert!(
            (mass - scan_mass).abs() <= 1e-12 * scan_mass,
            "{rule}: {mass} vs {scan_mass}"
        );
    }
    run(
        "vx-assemble",
        &[
            &t.arg("coarse_only.h5"),
            "--level",
            "2",
            "--coarse-material",
            "galerkin",
            "-o",
            &t.arg("x.h5"),
        ],
    )
    .one_line_error(&["no level 1", "--coarse-material fraction"]);
    assert!(!t.join("x.h5").exists());
}
