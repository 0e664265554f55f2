//! Disk full and unwritable folders: the episode stops with a message naming the file, earlier
//! episodes stay intact, and the stopped one recovers up to its last flushed chunk.
//!
//! Disk full uses a 3 MiB tmpfs, which needs root (CI and the dev machines run as root); without
//! it that test says so and checks only what it can. The unwritable folder is a read-only
//! tmpfs as root (root ignores permission bits), a mode-0500 folder otherwise.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use fiveshot_msgs::sensor_msgs::Image;
use fiveshot_msgs::std_msgs::Header;
use fiveshot_recordings::{
    EpisodeFile, EpisodeMeta, EpisodeWriter, Label, WriterOptions, recover, verify,
};

const MS: i64 = 1_000_000;

/// A tmpfs mounted at a fresh temp dir, unmounted on drop.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(options: &str) -> Option<Self> {
        let dir = tempfile::tempdir().ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(dir.path())
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(Self { dir })
    }
    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

/// Incompressible 64 KiB frames (an LCG), so the disk fills at a known pace.
fn noise_frame(i: i64) -> Image {
    let mut x = (i as u64).wrapping_mul(6_364_136_223_846_793_005) | 1;
    let data = (0..128 * 128 * 4)
        .map(|_| {
            x = x
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (x >> 56) as u8
        })
        .collect();
    let mut img = Image::rgb8(Header::new(i * 33 * MS, "front_camera"), 128, 128, data);
    img.encoding = "rgba8".into();
    img.step = 128 * 4;
    img
}

fn options() -> WriterOptions {
    WriterOptions {
        chunk_size_bytes: 256 * 1024,
        flush_interval: Duration::from_millis(1),
        sync_to_disk: false,
        ..WriterOptions::default()
    }
}

fn meta() -> EpisodeMeta {
    EpisodeMeta {
        task_id: "full".into(),
        ..EpisodeMeta::default()
    }
}

#[test]
fn disk_full_stops_the_episode_and_keeps_what_was_written() {
    let Some(fs) = Tmpfs::mount("size=3m") else {
        prerequisite_missing("mounting a tmpfs for the disk-full test failed (needs root)");
        return;
    };
    // A first, small episode completes.
    let first = fs.path().join("full_0000.mcap");
    let mut w = EpisodeWriter::create(&first, meta(), &[], options()).unwrap();
    for i in 0..5 {
        w.write(
            "/camera/front/image",
            i * 33 * MS,
            Some(i * 33 * MS),
            &noise_frame(i),
        )
        .unwrap();
    }
    w.finish(Label::Success, "", 200 * MS, &[]).unwrap();

    // The second fills the disk.
    let second = fs.path().join("full_0001.mcap");
    let mut w = EpisodeWriter::create(&second, meta(), &[], options()).unwrap();
    let part = w.part_path().to_owned();
    let mut written = 0;
    let err = loop {
        assert!(written < 200, "3 MiB should fill long before 200 x 64 KiB");
        let i = written;
        match w.write(
            "/camera/front/image",
            i * 33 * MS,
            Some(i * 33 * MS),
            &noise_frame(i),
        ) {
            Ok(()) => written += 1,
            Err(e) => break e,
        }
    };
    let message = err.to_string();
    assert!(message.contains(&part.display().to_string()), "{message}");
    assert!(message.contains("No space left on device"), "{message}");
    assert!(message.contains("fiveshot episodes recover"), "{message}");
    // Further writes fail fast, naming the file, and never touch the disk again.
    let again = w
        .write("/camera/front/image", 0, Some(0), &noise_frame(0))
        .unwrap_err()
        .to_string();
    assert!(again.contains("full_0001.mcap.part"), "{again}");
    drop(w);

    // The completed episode is intact (its sync report notes it has no joint states: these
    // episodes hold a front camera only).
    let v = verify(&first);
    assert!(
        v.problems.iter().all(|p| p.contains("sync:")),
        "{:?}",
        v.problems
    );
    assert_eq!(v.messages, 5);
    // The stopped one is an interrupted part that recovers (elsewhere: this disk is full).
    let ep = EpisodeFile::open(&part).unwrap();
    assert!(!ep.complete);
    let out_dir = tempfile::tempdir().unwrap();
    let out = out_dir.path().join("full_0001.mcap");
    let r = recover(&part, Some(&out), true).unwrap();
    assert!(
        r.messages > 0 && r.messages <= written as u64,
        "{} of {written}",
        r.messages
    );
    let rec = EpisodeFile::open(&out).unwrap();
    let result = rec.result.unwrap();
    assert_eq!(result.label, Label::Interrupted);
    // Its end is its last message's, not the time of recovery.
    assert_eq!(result.end_time_ns, (r.messages as i64 - 1) * 33 * MS);
    let v = verify(&out);
    // The recovered episode has only a front camera: the sync report says so, nothing else.
    assert!(
        v.problems.iter().all(|p| p.contains("sync:")),
        "{:?}",
        v.problems
    );
}

#[test]
fn an_unwritable_folder_refuses_the_episode_naming_the_path() {
    let (dir, _guard): (std::path::PathBuf, Box<dyn std::any::Any>) =
        match Tmpfs::mount("ro,size=1m") {
            Some(fs) => (fs.path().to_owned(), Box::new(fs)),
            None => {
                use std::os::unix::fs::PermissionsExt;
                let t = tempfile::tempdir().unwrap();
                std::fs::set_permissions(t.path(), std::fs::Permissions::from_mode(0o500)).unwrap();
                (t.path().to_owned(), Box::new(t))
            }
        };
    let path = dir.join("ro_0000.mcap");
    let err = EpisodeWriter::create(&path, meta(), &[], options())
        .unwrap_err()
        .to_string();
    assert!(err.contains("ro_0000.mcap.part"), "{err}");
    assert!(
        err.contains("Read-only file system") || err.contains("Permission denied"),
        "{err}"
    );
    assert!(!path.exists());
}

/// A prerequisite of a test is missing: under CI (`CI` set, as `.ci/run` does) that is a
/// failure, so a test cannot pass untested; elsewhere the test is skipped, saying so.
fn prerequisite_missing(what: &str) {
    assert!(
        std::env::var_os("CI").is_none(),
        "{what}: CI must run this test"
    );
    eprintln!("{what}; skipped");
}
