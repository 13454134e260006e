//! How much memory a run may still take, so that a step whose size comes
//! from its input (a declared dataset shape, a factor's fill) is refused
//! with a message instead of aborting on a failed allocation.

/// Bytes this process can still allocate: the kernel's MemAvailable, capped
/// by the address-space limit (`ulimit -v`) when one is set. None when
/// neither is known.
pub fn available() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|text| {
            let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
            let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kb * 1024)
        });
    let address_space = std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|text| address_space_limit(&text));
    match (meminfo, address_space) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// The soft address-space limit in bytes from the text of
/// /proc/self/limits ("Max address space  SOFT  HARD  bytes"); None when
/// unlimited or absent.
fn address_space_limit(limits: &str) -> Option<u64> {
    let line = limits
        .lines()
        .find(|l| l.starts_with("Max address space"))?;
    line.split_whitespace().nth(3)?.parse().ok()
}

/// Human-readable size (binary units).
pub fn format_bytes(bytes: u64) -> String {
    const UNITS: [&str; 7] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

/// Refuse an allocation of `bytes` (None: the size overflows) larger than
/// the memory available; the error names `what`.
pub fn check_fits(bytes: Option<u64>, what: &str) -> anyhow::Result<()> {
    let avail = available();
    match (bytes, avail) {
        (None, _) => anyhow::bail!("{what}: its size overflows 64 bits"),
        (Some(b), Some(a)) if b > a => anyhow::bail!(
            "{what}: needs {} but only {} of memory is available",
            format_bytes(b),
            format_bytes(a)
        ),
        _ => Ok(()),
    }
}

/// Refuse an array of `shape` with `element` bytes per value that does not
/// fit in memory; the error names `what` and the shape.
pub fn check_array_fits(shape: &[usize], element: usize, what: &str) -> anyhow::Result<()> {
    let bytes = shape
        .iter()
        .try_fold(element as u64, |acc, &s| acc.checked_mul(s as u64));
    check_fits(bytes, &format!("{what} of shape {shape:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_read_plainly_and_huge_ones_are_refused() {
        assert_eq!(format_bytes(512), "512 B");
        assert_eq!(format_bytes(3 << 30), "3.0 GiB");
        assert!(available().is_some());
        let e = check_fits(Some(1 << 60), "dataset /x")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("dataset /x: needs 1.0 EiB"), "{e}");
        assert!(check_fits(None, "y").is_err());
        assert!(check_fits(Some(1024), "z").is_ok());
    }

    #[test]
    fn the_address_space_limit_is_read_from_the_limits_table() {
        let table = |soft: &str| {
            format!(
                "Limit                     Soft Limit           Hard Limit           Units     \n\
                 Max cpu time              unlimited            unlimited            seconds   \n\
                 Max address space         {soft:<21}unlimited            bytes     \n\
                 Max file locks            unlimited            unlimited            locks     \n"
            )
        };
        assert_eq!(address_space_limit(&table("2147483648")), Some(2 << 30));
        assert_eq!(address_space_limit(&table("unlimited")), None);
        assert_eq!(address_space_limit("Max cpu time 1 1 seconds\n"), None);
        // This process's own table parses (a number or unlimited).
        let own = std::fs::read_to_string("/proc/self/limits").unwrap();
        assert!(own.lines().any(|l| l.starts_with("Max address space")));
    }
}
