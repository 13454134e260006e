//! Option value types shared by the tools (a region, a tilt, a stored
//! precision), parsed while the arguments are parsed (exit 2 when malformed).

use super::values::number;

/// A region of `--region`: a box in metres, or a text file of node indices.
#[derive(Debug, Clone, PartialEq)]
pub enum RegionArg {
    Box { min: [f64; 3], max: [f64; 3] },
    NodeFile(std::path::PathBuf),
}

/// "XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX" in metres (minimum <= maximum on every
/// axis), or "nodes:FILE".
pub fn region(s: &str) -> Result<RegionArg, String> {
    if let Some(path) = s.strip_prefix("nodes:") {
        if path.is_empty() {
            return Err("expected nodes:FILE with a file name".into());
        }
        return Ok(RegionArg::NodeFile(path.into()));
    }
    let bad =
        || format!("expected XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX in metres or nodes:FILE, found {s:?}");
    let v: Vec<f64> = s
        .split(',')
        .map(|t| number(t.trim()))
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    let [x0, y0, z0, x1, y1, z1] = v[..] else {
        return Err(bad());
    };
    let (min, max) = ([x0, y0, z0], [x1, y1, z1]);
    if (0..3).any(|c| min[c] > max[c]) {
        return Err(format!(
            "box minimum {min:?} exceeds maximum {max:?} on some axis"
        ));
    }
    Ok(RegionArg::Box { min, max })
}

/// A tilt AXIS,DEGREES with AXIS x, y, z or AX,AY,AZ (e.g. x,30 or
/// 1,1,0,25): a non-zero axis and the angle in degrees.
pub fn tilt(s: &str) -> Result<([f64; 3], f64), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || {
        format!("expected AXIS,DEGREES with AXIS x, y, z or AX,AY,AZ (e.g. x,30 or 1,1,0,25), found {s:?}")
    };
    let (axis, deg) = match parts[..] {
        [a, d] => {
            let axis = match a {
                "x" | "X" => [1.0, 0.0, 0.0],
                "y" | "Y" => [0.0, 1.0, 0.0],
                "z" | "Z" => [0.0, 0.0, 1.0],
                _ => return Err(bad()),
            };
            (axis, number(d).map_err(|_| bad())?)
        }
        [x, y, z, d] => {
            let n = |t: &str| number(t).map_err(|_| bad());
            ([n(x)?, n(y)?, n(z)?], n(d)?)
        }
        _ => return Err(bad()),
    };
    let len = axis.iter().map(|a| a * a).sum::<f64>().sqrt();
    if !(len.is_finite() && len > 0.0) {
        return Err(bad());
    }
    Ok((axis, deg))
}

/// Stored precision of trajectory frames, as an option value.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PrecisionArg {
    F32,
    F64,
}

impl From<PrecisionArg> for voxsim::model::Precision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::F32 => voxsim::model::Precision::F32,
            PrecisionArg::F64 => voxsim::model::Precision::F64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn region_is_an_ordered_box_or_a_node_file() {
        assert_eq!(
            region("0,0,0.045,1,1,1"),
            Ok(RegionArg::Box {
                min: [0.0, 0.0, 0.045],
                max: [1.0, 1.0, 1.0]
            })
        );
        assert_eq!(
            region("nodes:set.txt"),
            Ok(RegionArg::NodeFile("set.txt".into()))
        );
        for bad in [
            "1,2,3",
            "0,0,0,1,1",
            "0,0,0,1,1,nan",
            "0,2,0,1,1,1",
            "nodes:",
            "a,b,c,d,e,f",
        ] {
            assert!(region(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn tilt_takes_a_named_or_given_nonzero_axis_and_degrees() {
        assert_eq!(tilt("x,30"), Ok(([1.0, 0.0, 0.0], 30.0)));
        assert_eq!(tilt("1,1,0,25"), Ok(([1.0, 1.0, 0.0], 25.0)));
        for bad in ["w,10", "0,0,0,5", "x", "x,inf", "1,2,3", "x,30,1"] {
            assert!(tilt(bad).is_err(), "{bad}");
        }
    }
}
