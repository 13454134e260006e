//! Materials by class label: the table every FEM assembly takes, and its
//! TOML form (the `--material` file of vx-assemble, docs/formats.md):
//!
//! ```toml
//! default = "muscle"          # optional: material for labels without an entry
//! [[material]]
//! name = "muscle"
//! label = 1
//! youngs_modulus = 25e3       # Pa
//! poisson_ratio = 0.45
//! density = 1060.0            # kg/m^3
//! ```

use anyhow::{bail, Result};
use serde::Deserialize;

use super::element::ElementKind;
use crate::model::Material;

/// Relaxed human skeletal muscle, the default material. Young's modulus
/// 25 kPa: sonoelastography of relaxed quadriceps, 25 +- 6 kPa at 60 Hz
/// (Levinson, Shinagawa & Sato 1995, J. Biomech. 28:1145); Poisson's ratio
/// 0.45 (nearly incompressible; 0.5 is not admissible for this element);
/// density 1060 kg/m^3 (Mendez & Keys 1960, Metabolism 9:184).
pub fn skeletal_muscle() -> Material {
    Material {
        name: "skeletal muscle (default)".into(),
        label: 1,
        youngs_modulus: 25.0e3,
        poisson_ratio: 0.45,
        density: 1060.0,
    }
}

/// Materials by class label, plus an optional material for every label not
/// listed.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MaterialTable {
    pub materials: Vec<Material>,
    /// Index into `materials` used for labels without their own entry.
    pub fallback: Option<usize>,
    /// The brick every element is built of.
    pub element: ElementKind,
}

impl MaterialTable {
    /// One material for every element.
    pub fn homogeneous(material: Material) -> Self {
        MaterialTable {
            materials: vec![material],
            fallback: Some(0),
            element: ElementKind::Trilinear,
        }
    }

    /// Index of the material of class `label`.
    pub fn lookup(&self, label: u8) -> Option<usize> {
        self.materials
            .iter()
            .position(|m| m.label == label)
            .or(self.fallback)
    }

    /// Check each material's values are physical.
    pub fn validate(&self) -> Result<()> {
        if self.materials.is_empty() {
            bail!("material table is empty: give at least one material");
        }
        for m in &self.materials {
            if !(m.youngs_modulus.is_finite() && m.youngs_modulus > 0.0) {
                bail!(
                    "material {:?}: Young's modulus must be a positive number of pascals, found {}",
                    m.name,
                    m.youngs_modulus
                );
            }
            if !(m.poisson_ratio.is_finite() && m.poisson_ratio > -1.0 && m.poisson_ratio < 0.5) {
                bail!(
                    "material {:?}: Poisson's ratio must lie in (-1, 0.5), found {} (0.5 is incompressible and not supported by this displacement element)",
                    m.name,
                    m.poisson_ratio
                );
            }
            if !(m.density.is_finite() && m.density > 0.0) {
                bail!(
                    "material {:?}: density must be positive (kg/m^3), found {}",
                    m.name,
                    m.density
                );
            }
        }
        Ok(())
    }
}

/// The TOML form: `[[material]]` entries (the fields of [`Material`]) and
/// an optional `default` naming the entry for unlisted labels.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialFile {
    default: Option<String>,
    material: Vec<Material>,
}

impl MaterialTable {
    /// Parses and validates the TOML form (module doc).
    pub fn from_toml(text: &str) -> Result<Self> {
        let file: MaterialFile = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("invalid material file: {}", e.message()))?;
        let materials = file.material;
        if materials.is_empty() {
            bail!("no [[material]] entries");
        }
        for (i, m) in materials.iter().enumerate() {
            if materials[..i].iter().any(|o| o.label == m.label) {
                bail!("label {} appears in more than one [[material]]", m.label);
            }
        }
        let fallback = match file.default {
            None => None,
            Some(name) => match materials.iter().position(|m| m.name == name) {
                Some(i) => Some(i),
                None => bail!("default = {name:?} names no [[material]] entry"),
            },
        };
        let table = MaterialTable {
            materials,
            fallback,
            element: ElementKind::Trilinear,
        };
        table.validate()?;
        Ok(table)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_toml_form_reads_entries_and_the_default() {
        let t = MaterialTable::from_toml(
            "default = \"b\"\n[[material]]\nname = \"a\"\nlabel = 1\nyoungs_modulus = 1e4\npoisson_ratio = 0.3\ndensity = 1000.0\n[[material]]\nname = \"b\"\nlabel = 2\nyoungs_modulus = 2e4\npoisson_ratio = 0.4\ndensity = 1100.0\n",
        )
        .unwrap();
        assert_eq!(t.materials.len(), 2);
        assert_eq!(t.lookup(2), Some(1));
        assert_eq!(t.lookup(7), Some(1), "unlisted labels take the default");
        assert_eq!(t.materials[0].youngs_modulus, 1e4);
    }

    #[test]
    fn the_toml_form_refuses_what_it_cannot_mean() {
        let entry = |label: u8, nu: f64| {
            format!("[[material]]\nname = \"m{label}\"\nlabel = {label}\nyoungs_modulus = 1e4\npoisson_ratio = {nu}\ndensity = 1000.0\n")
        };
        let err = |text: &str| MaterialTable::from_toml(text).unwrap_err().to_string();
        assert!(err(&(entry(1, 0.3) + &entry(1, 0.3))).contains("more than one"));
        assert!(err(&format!("default = \"x\"\n{}", entry(1, 0.3))).contains("names no"));
        assert!(err(&entry(1, 0.5)).contains("Poisson"));
        assert!(err("").contains("invalid material file"));
        assert!(err(&entry(1, 0.3).replace("density", "densty")).contains("invalid material file"));
        assert!(err("material = []").contains("no [[material]]"));
    }
}
