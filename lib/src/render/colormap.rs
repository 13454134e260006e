//! The paper's stress colour map (section 4, Fig. 3): per frame the maximum
//! is found, each value is set between `bias` and 255 by its ratio to the
//! maximum; `bias` is green, 255 is red, linear in between. The 8-bit index
//! is also the "density" that drives opacity in volume mode.

use anyhow::{bail, Result};

/// Pure green, the colour of index `bias` (value 0).
pub const GREEN: [u8; 3] = [0, 255, 0];
/// Pure red, the colour of index 255 (the maximum).
pub const RED: [u8; 3] = [255, 0, 0];

/// How the maximum of the map is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    /// The maximum of each frame (the paper's choice; animations may flicker).
    Frame,
    /// The maximum over all rendered frames.
    Global,
    /// A fixed maximum in field units.
    Fixed(f64),
}

impl std::str::FromStr for Range {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "frame" => Ok(Range::Frame),
            "global" => Ok(Range::Global),
            other => match other.parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(Range::Fixed(v)),
                _ => bail!(
                    "--range: expected 'frame', 'global' or a positive maximum value, found {other:?}"
                ),
            },
        }
    }
}

/// The colour map: `bias` in 0..=254.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorMap {
    pub bias: u8,
}

impl Default for ColorMap {
    fn default() -> Self {
        ColorMap { bias: 64 }
    }
}

impl ColorMap {
    pub fn new(bias: u32) -> Result<Self> {
        if bias > 254 {
            bail!(
                "--bias: expected an integer in 0..=254 (index of the minimum value), found {bias}"
            );
        }
        Ok(ColorMap { bias: bias as u8 })
    }

    /// The 8-bit index of `value` for a map whose maximum is `max`:
    /// bias + ratio * (255 - bias), ratio clamped to [0, 1]. A non-positive
    /// maximum (an unloaded frame) maps everything to `bias`.
    pub fn index(&self, value: f64, max: f64) -> u8 {
        let ratio = if max > 0.0 && value.is_finite() {
            (value / max).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let span = 255.0 - self.bias as f64;
        (self.bias as f64 + (ratio * span).round()) as u8
    }

    /// Colour of an index: green at `bias`, red at 255, linear in between
    /// (indices below `bias` are green).
    pub fn color_of_index(&self, index: u8) -> [u8; 3] {
        let span = 255 - self.bias as u32;
        let k = (index.max(self.bias) - self.bias) as u32;
        // Exact integer endpoints: k = 0 -> green, k = span -> red.
        let r = (255 * k + span / 2) / span;
        [r as u8, (255 - r) as u8, 0]
    }

    /// Colour of `value` for a map with maximum `max`.
    pub fn color(&self, value: f64, max: f64) -> [u8; 3] {
        self.color_of_index(self.index(value, max))
    }
}

/// Largest finite value (0 when there is none).
pub fn max_finite(values: &[f64]) -> f64 {
    values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_exactly_green_and_red() {
        for bias in [0u32, 1, 64, 128, 254] {
            let m = ColorMap::new(bias).unwrap();
            assert_eq!(m.color(0.0, 10.0), GREEN, "bias {bias}");
            assert_eq!(m.color(10.0, 10.0), RED, "bias {bias}");
            assert_eq!(m.color(25.0, 10.0), RED, "clamped above");
            assert_eq!(m.index(0.0, 10.0), bias as u8);
            assert_eq!(m.index(10.0, 10.0), 255);
        }
    }

    #[test]
    fn linear_in_between_and_monotone() {
        let m = ColorMap::new(0).unwrap();
        let c = m.color(5.0, 10.0);
        assert!(
            (c[0] as i32 - 128).abs() <= 1 && (c[1] as i32 - 127).abs() <= 1,
            "{c:?}"
        );
        let mut last = 0;
        for i in 0..=100 {
            let c = m.color(i as f64, 100.0);
            assert!(c[0] >= last);
            assert_eq!(c[0] as u32 + c[1] as u32, 255);
            last = c[0];
        }
    }

    #[test]
    fn bad_values() {
        assert!(ColorMap::new(255).is_err());
        assert!("fram".parse::<Range>().is_err());
        assert!("-1".parse::<Range>().is_err());
        assert_eq!("2.5".parse::<Range>().unwrap(), Range::Fixed(2.5));
        let m = ColorMap::default();
        assert_eq!(m.color(f64::NAN, 1.0), GREEN);
        assert_eq!(m.color(3.0, 0.0), GREEN);
    }
}
