//! The paper's stress colour map (section 4, Fig. 3): per frame the maximum
//! is found, each value is set between `bias` and 255 by its ratio to the
//! maximum; `bias` is green, 255 is red, linear in between. The 8-bit index
//! is also the "density" that drives opacity in volume mode.

use anyhow::{bail, Result};

/// Pure green, the colour of index `bias` (value 0).
pub const GREEN: [u8; 3] = [0, 255, 0];
/// Pure red, the colour of index 255 (the maximum).
pub const RED: [u8; 3] = [255, 0, 0];

/// How the ends of the map are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    /// The top at the 98th percentile of the field over the body in all
    /// rendered frames (the default): a loaded hot spot no longer squeezes
    /// the rest of the body into one colour; higher values show the top
    /// colour and the bar reads ">=".
    Robust,
    /// The maximum of each frame (the paper's choice; animations may flicker).
    Frame,
    /// The maximum over all rendered frames.
    Global,
    /// Fixed ends in field units.
    Fixed { min: f64, max: f64 },
}

/// The percentile [`Range::Robust`] puts at the top of the map.
pub const ROBUST_PERCENTILE: f64 = 98.0;

impl std::str::FromStr for Range {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let number = |t: &str| t.trim().parse::<f64>().ok().filter(|v| v.is_finite());
        match s {
            "robust" => Ok(Range::Robust),
            "frame" => Ok(Range::Frame),
            "global" => Ok(Range::Global),
            other => match other.split_once(',') {
                None => match number(other) {
                    Some(max) if max > 0.0 => Ok(Range::Fixed { min: 0.0, max }),
                    _ => bail!("expected robust, frame, global, MAX or MIN,MAX, found {other:?}"),
                },
                Some((a, b)) => match (number(a), number(b)) {
                    (Some(min), Some(max)) if min < max => Ok(Range::Fixed { min, max }),
                    _ => bail!("expected MIN,MAX with MIN < MAX (field units), found {other:?}"),
                },
            },
        }
    }
}

/// The value at percentile `p` (0..=100) of the finite values, None when
/// there are none (nearest rank).
pub fn percentile(values: impl Iterator<Item = f64>, p: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    let last = v.len() - 1;
    let k = (((p / 100.0) * last as f64).round() as usize).min(last);
    let (_, x, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    Some(*x)
}

/// Smallest finite value (0 when there is none).
pub fn min_finite(values: &[f64]) -> f64 {
    let m = values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::INFINITY, f64::min);
    if m.is_finite() {
        m
    } else {
        0.0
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
            bail!("expected an integer in 0..=254 (index of the minimum value), found {bias}");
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
        assert_eq!(
            "2.5".parse::<Range>().unwrap(),
            Range::Fixed { min: 0.0, max: 2.5 }
        );
        assert_eq!(
            "-1,3".parse::<Range>().unwrap(),
            Range::Fixed {
                min: -1.0,
                max: 3.0
            }
        );
        assert!("3,1".parse::<Range>().is_err());
        assert_eq!("robust".parse::<Range>().unwrap(), Range::Robust);
        assert_eq!(
            percentile([5.0, 1.0, 3.0, f64::NAN, 2.0, 4.0].into_iter(), 50.0),
            Some(3.0)
        );
        assert_eq!(percentile([7.0].into_iter(), 98.0), Some(7.0));
        assert_eq!(percentile(std::iter::empty(), 98.0), None);
        let m = ColorMap::default();
        assert_eq!(m.color(f64::NAN, 1.0), GREEN);
        assert_eq!(m.color(3.0, 0.0), GREEN);
    }
}
