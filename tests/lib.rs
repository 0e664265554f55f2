//! Helpers shared by the cross-crate tests in this folder (real zenoh sessions on loopback).

use std::net::TcpListener;

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(0)
}

/// Benchmark reports: each bench owns one section of docs/BENCHMARKS.md, between
/// `<!-- NAME:begin -->` and `<!-- NAME:end -->`, and rewrites only that section.
pub mod report {
    use std::path::{Path, PathBuf};

    /// docs/BENCHMARKS.md of this checkout.
    pub fn benchmarks_md() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/BENCHMARKS.md")
    }

    /// One line describing this machine: CPU model, cores, OS.
    pub fn machine() -> String {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|m| m.trim().to_owned())
            })
            .unwrap_or_else(|| "unknown CPU".into());
        let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
        format!("{cpu}, {cores} cores available, {}", std::env::consts::OS)
    }

    /// Replaces (or appends) the section `name` of `file` with `body`.
    pub fn write_section(file: &Path, name: &str, body: &str) -> anyhow::Result<()> {
        let begin = format!("<!-- {name}:begin -->");
        let end = format!("<!-- {name}:end -->");
        let old = std::fs::read_to_string(file).unwrap_or_else(|_| "# Benchmarks\n".into());
        let section = format!("{begin}\n{}\n{end}", body.trim_end());
        let new = match (old.find(&begin), old.find(&end)) {
            (Some(b), Some(e)) if e > b => {
                format!("{}{section}{}", &old[..b], &old[e + end.len()..])
            }
            _ => format!("{}\n{section}\n", old.trim_end()),
        };
        std::fs::write(file, new).map_err(|e| anyhow::anyhow!("writing {}: {e}", file.display()))
    }

    /// The p-th percentile (0..=100) of `sorted` (ascending).
    pub fn percentile(sorted: &[f64], p: f64) -> f64 {
        if sorted.is_empty() {
            return f64::NAN;
        }
        let rank = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
        sorted[rank.min(sorted.len() - 1)]
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn sections_are_replaced_in_place() {
            let dir = tempfile::tempdir().unwrap();
            let f = dir.path().join("B.md");
            std::fs::write(&f, "# B\n\nintro\n").unwrap();
            write_section(&f, "x", "one").unwrap();
            write_section(&f, "y", "two").unwrap();
            write_section(&f, "x", "three").unwrap();
            let s = std::fs::read_to_string(&f).unwrap();
            assert!(s.contains("<!-- x:begin -->\nthree\n<!-- x:end -->"), "{s}");
            assert!(s.contains("two") && !s.contains("one") && s.starts_with("# B\n\nintro"));
        }

        #[test]
        fn percentiles() {
            let v: Vec<f64> = (1..=100).map(f64::from).collect();
            assert_eq!(percentile(&v, 50.0), 51.0);
            assert_eq!(percentile(&v, 99.0), 99.0);
            assert_eq!(percentile(&v, 100.0), 100.0);
        }
    }
}
