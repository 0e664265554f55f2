//! Any bytes as an episode file: opening it, verifying it, reading its messages, recovering it
//! and loading it as training samples never panic (overflow checks on), whatever the damage;
//! each either reads or returns an error. Episodes come from disks, other machines and other
//! tools, so the reader is the format's exposed surface.
//!
//! The bytes are written to a file in a private temporary folder (the reader's API is by path,
//! as every caller's is), under both names an episode can have: `*.mcap` (a finished file,
//! summary expected) and `*.mcap.part` (an interrupted one, read up to its damage).
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use fiveshot_recordings::dataset::{DatasetConfig, load_episode};
use fiveshot_recordings::{EpisodeFile, recover, verify};
use libfuzzer_sys::fuzz_target;

fn folder() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = std::env::var_os("FUZZ_TMP")
            .map(PathBuf::from)
            .unwrap_or_else(std::env::temp_dir);
        let dir = base.join(format!("fiveshot-fuzz-episode-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("a temporary folder");
        dir
    })
}

fuzz_target!(|bytes: &[u8]| {
    let dir = folder();
    let cfg = DatasetConfig::default();
    for name in ["fuzz_0000.mcap", "fuzz_0000.mcap.part"] {
        let path = dir.join(name);
        std::fs::write(&path, bytes).expect("writing the input");
        if let Ok(episode) = EpisodeFile::open(&path) {
            let _ = episode.duration_s();
            let _ = episode.frames_per_camera();
            if let Ok(messages) = episode.messages() {
                for m in messages.take(10_000) {
                    if m.is_err() {
                        break;
                    }
                }
            }
        }
        let v = verify(&path);
        let _ = v.ok();
        let _ = v.admit(true);
        let _ = load_episode(&path, 0, &cfg);
        let out = dir.join("recovered.mcap");
        let _ = recover(&path, Some(&out), true);
        let _ = std::fs::remove_file(&out);
        let _ = std::fs::remove_file(&path);
    }
});
