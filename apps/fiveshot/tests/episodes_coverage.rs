//! `fiveshot episodes coverage` on recorded episodes: the summary is of the tier each file's
//! metadata names (the scene it was laid out in), whatever `--tier` says.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_fiveshot");

fn fiveshot(args: &[&str]) -> String {
    let out = Command::new(BIN)
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "fiveshot {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn coverage_is_of_the_tier_the_episodes_were_recorded_in() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    fiveshot(&[
        "corpus",
        "--out",
        out,
        "--tasks",
        "press_red_button",
        "--tier",
        "paper",
        "--episodes-per-task",
        "1",
        "--image-size",
        "32",
        "--jobs",
        "1",
    ]);
    // Asked in the wide tier, it still reports the paper tier the file was laid out in.
    let text = fiveshot(&["episodes", "coverage", out, "--tier", "wide"]);
    assert!(
        text.contains("(paper tier) press_red_button: 1 demonstration layouts"),
        "{text}"
    );
    // One demonstration covers most of the paper tier's small squares (and little of the
    // task file's ranges, which a wide-tier reading would have scored).
    let i = text.find("% within 40 mm").unwrap();
    let start = text[..i].rfind(' ').unwrap() + 1;
    let share: f64 = text[start..i].parse().unwrap();
    assert!(share > 50.0, "{text}");
}
