//! Helpers shared by the cross-crate tests in this folder and the drivers' bus tests (real
//! zenoh sessions on loopback).

use std::net::TcpListener;

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(0)
}

/// A zenoh peer in a process of its own that subscribes to a key expression and stops reading
/// after its first sample, as a hung viewer or a Python script paused in a debugger does: its
/// receive path blocks, so the link to it fills up. A separate process because zenoh's
/// receive threads are shared by every session of a process: a blocked one in the test's own
/// process would stall the sessions under test too, which no real deployment does.
///
/// The test binary must contain the entry point, an ignored test named
/// [`StuckPeer::ENTRY`] that calls [`StuckPeer::main`]; [`StuckPeer::spawn`] runs this binary
/// again with only that test.
// A test helper: failing to start the peer fails the test; the child talks over stdout.
#[allow(clippy::expect_used, clippy::print_stdout)]
pub mod stuck_peer {
    use std::io::{BufRead, BufReader};
    use std::process::{Child, Command, Stdio};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::{Duration, Instant};

    const ENV: &str = "FIVESHOT_STUCK_PEER";

    /// The child process; killed on drop.
    #[derive(Debug)]
    pub struct StuckPeer {
        child: Child,
        received: Arc<AtomicBool>,
    }

    impl StuckPeer {
        /// The name of the entry-point test in the test binary.
        pub const ENTRY: &'static str = "stuck_peer_process";

        /// Starts the peer: it connects to `tcp/127.0.0.1:port`, subscribes to `key` and
        /// blocks on its first sample. Returns once it is subscribed.
        pub fn spawn(port: u16, key: &str) -> Self {
            let exe = std::env::current_exe().expect("the test binary");
            let mut child = Command::new(exe)
                .args(["--exact", Self::ENTRY, "--ignored", "--nocapture"])
                .env(ENV, format!("{port} {key}"))
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .expect("start the stuck peer");
            let stdout = child.stdout.take().expect("piped stdout");
            let (subscribed, received) = (
                Arc::new(AtomicBool::new(false)),
                Arc::new(AtomicBool::new(false)),
            );
            {
                let (subscribed, received) = (subscribed.clone(), received.clone());
                std::thread::spawn(move || {
                    for line in BufReader::new(stdout).lines() {
                        match line.as_deref() {
                            Ok("stuck-peer: subscribed") => {
                                subscribed.store(true, Ordering::Relaxed);
                            }
                            Ok("stuck-peer: received") => {
                                received.store(true, Ordering::Relaxed);
                            }
                            Ok(_) => {}
                            Err(_) => break,
                        }
                    }
                });
            }
            let deadline = Instant::now() + Duration::from_secs(20);
            while !subscribed.load(Ordering::Relaxed) {
                assert!(
                    Instant::now() < deadline,
                    "the stuck peer did not subscribe"
                );
                std::thread::sleep(Duration::from_millis(10));
            }
            Self { child, received }
        }

        /// Whether it got a sample (and so is blocked): proof that the test had a stuck peer.
        pub fn received(&self) -> bool {
            self.received.load(Ordering::Relaxed)
        }

        /// The entry point: does nothing unless [`StuckPeer::spawn`] started this process.
        pub fn main() {
            let Ok(spec) = std::env::var(ENV) else {
                return;
            };
            let (port, key) = spec.split_once(' ').expect("PORT KEY");
            let runtime = tokio::runtime::Runtime::new().expect("tokio");
            runtime.block_on(async {
                let mut config = zenoh::Config::default();
                for (k, v) in [
                    ("mode", "\"peer\"".to_owned()),
                    ("scouting/multicast/enabled", "false".to_owned()),
                    ("listen/endpoints", "[]".to_owned()),
                    ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
                ] {
                    config.insert_json5(k, &v).expect("zenoh config");
                }
                let session = zenoh::open(config).await.expect("open the stuck peer");
                let _subscriber = session
                    .declare_subscriber(key)
                    .callback(|_sample| {
                        println!("stuck-peer: received");
                        // Never returns: this session's receive path is blocked for good.
                        loop {
                            std::thread::sleep(Duration::from_secs(3600));
                        }
                    })
                    .await
                    .expect("subscribe");
                println!("stuck-peer: subscribed");
                // Until the test kills it (or a minute, should it not).
                tokio::time::sleep(Duration::from_secs(60)).await;
            });
        }
    }

    impl Drop for StuckPeer {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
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
