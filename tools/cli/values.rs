//! clap value parsers of numbers and number triples shared by the tools: a
//! malformed value is rejected while the arguments are parsed (exit 2).

/// clap value parsers for numbers: a malformed number is rejected while the
/// arguments are parsed (exit 2), written `--dt nan` or `--dt=nan` alike.
pub(crate) fn number(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("expected a number, found {s:?}"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("expected a finite number, found {s:?}"))
    }
}

/// Any finite number.
pub fn finite(s: &str) -> Result<f64, String> {
    number(s)
}

/// Three comma-separated finite numbers X,Y,Z (a force, gravity, a
/// velocity).
pub fn vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts[..] else {
        return Err(format!(
            "expected three comma-separated numbers X,Y,Z, found {s:?}"
        ));
    };
    Ok([number(x)?, number(y)?, number(z)?])
}

/// A voxel size X,Y,Z in metres: three positive lengths, none over 10 cm
/// (larger ones are millimetres given as metres).
pub fn spacing(s: &str) -> Result<[f64; 3], String> {
    let v = vec3(s)?;
    if v.iter().any(|&x| x <= 0.0) {
        return Err(format!(
            "expected three positive lengths in metres, found {s:?}"
        ));
    }
    if v.iter().any(|&x| x > 0.1) {
        return Err(format!(
            "{s:?} is more than 10 cm per voxel; give metres (e.g. 0.00033,0.00033,0.001)"
        ));
    }
    Ok(v)
}

/// Three comma-separated voxel indices (non-negative integers) X,Y,Z.
pub fn index3(s: &str) -> Result<[usize; 3], String> {
    let bad = || format!("expected three comma-separated integers X,Y,Z >= 0, found {s:?}");
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts[..] else {
        return Err(bad());
    };
    let int = |t: &str| t.parse::<usize>().map_err(|_| bad());
    Ok([int(x)?, int(y)?, int(z)?])
}

/// Three comma-separated positive integers X,Y,Z (a volume's size).
pub fn dims3(s: &str) -> Result<[usize; 3], String> {
    let d = index3(s)?;
    if d.contains(&0) {
        return Err(format!("expected three sizes of at least 1, found {s:?}"));
    }
    Ok(d)
}

/// An interval LO,HI of finite numbers with LO <= HI.
pub fn interval(s: &str) -> Result<(f64, f64), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [lo, hi] = parts[..] else {
        return Err(format!("expected LO,HI, found {s:?}"));
    };
    let (lo, hi) = (number(lo)?, number(hi)?);
    if lo > hi {
        return Err(format!("expected LO <= HI, found {s:?}"));
    }
    Ok((lo, hi))
}

/// A finite number > 0.
pub fn positive(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("expected a positive number, found {s:?}"))
    }
}

/// A finite number >= 0.
pub fn non_negative(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("expected a number >= 0, found {s:?}"))
    }
}

/// A parser of numbers strictly between `lo` and `hi`.
pub fn between(lo: f64, hi: f64) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync {
    move |s| {
        let v = number(s)?;
        if v > lo && v < hi {
            Ok(v)
        } else {
            Err(format!(
                "expected a number between {lo} and {hi} (both excluded), found {s:?}"
            ))
        }
    }
}

/// A parser of numbers from `lo` to `hi`, both included.
pub fn from_to(lo: f64, hi: f64) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync {
    move |s| {
        let v = number(s)?;
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(format!("expected a number from {lo} to {hi}, found {s:?}"))
        }
    }
}

/// A number in [0, 1].
pub fn fraction(s: &str) -> Result<f64, String> {
    let v = number(s)?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("expected a number from 0 to 1, found {s:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interval_parsers_keep_their_ends() {
        let open = between(1.0, 170.0);
        assert_eq!(open("30"), Ok(30.0));
        assert!(open("1").is_err() && open("170").is_err() && open("nan").is_err());
        let closed = from_to(0.05, 2.0);
        assert_eq!(closed("0.05"), Ok(0.05));
        assert_eq!(closed("2"), Ok(2.0));
        assert!(closed("2.5").is_err() && closed("0").is_err());
    }

    #[test]
    fn volume_parsers_check_what_a_volume_needs() {
        assert_eq!(spacing("3.3e-4,3.3e-4,1e-3"), Ok([3.3e-4, 3.3e-4, 1e-3]));
        for bad in ["1,1,1", "0,1e-3,1e-3", "-1e-3,1e-3,1e-3", "1e-3,1e-3"] {
            assert!(spacing(bad).is_err(), "{bad}");
        }
        assert_eq!(index3("0, 12,3"), Ok([0, 12, 3]));
        for bad in ["1,2", "1,-2,3", "1,2.5,3", "a,b,c"] {
            assert!(index3(bad).is_err(), "{bad}");
        }
        assert_eq!(dims3("256,256,1"), Ok([256, 256, 1]));
        assert!(dims3("256,0,1").is_err());
        assert_eq!(interval("-1,1"), Ok((-1.0, 1.0)));
        assert_eq!(interval("2,2"), Ok((2.0, 2.0)));
        for bad in ["5,1", "1", "1,2,3", "nan,1"] {
            assert!(interval(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn vec3_takes_three_finite_numbers_only() {
        assert_eq!(vec3("0, -9.81,1e3"), Ok([0.0, -9.81, 1000.0]));
        for bad in ["1,2", "1,2,3,4", "1,x,3", "1,inf,3", "", "1,,3"] {
            assert!(vec3(bad).is_err(), "{bad:?}");
        }
    }
}
