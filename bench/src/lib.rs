//! What the benchmark programs share: reading the process's memory figures.

/// A memory figure of this process from `/proc/self/status` (`"VmRSS:"` now, `"VmHWM:"` the
/// peak), MiB; `None` where the file or the field is missing (not Linux).
pub fn status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line[field.len()..].trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kib / 1024.0)
}

/// Peak resident memory of this process so far, MiB.
pub fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_peak_is_at_least_the_current_resident_size() {
        if let (Some(now), Some(peak)) = (super::status_mib("VmRSS:"), super::peak_rss_mib()) {
            assert!(peak >= now && now > 0.0, "rss {now} peak {peak}");
        }
    }
}
