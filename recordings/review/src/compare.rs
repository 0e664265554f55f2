//! `fiveshot review DIR --skills SKILLS --compare SHEET.png`: does a skill code mean the same
//! thing everywhere? A contact sheet with one row per level-1 code: the front camera's frame
//! at the moments that code starts (its label changes to it), across episodes and tasks (the
//! paper's Fig. 3 idea). Episodes take turns in each row, so one long episode cannot fill it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use fiveshot_recordings::RecordingError;
use fiveshot_recordings::dataset::{Dataset, DatasetConfig};
use image::{ImageEncoder, RgbImage};

use crate::{ReviewError, SkillTrack};

/// Thumbnail side, px, and the gap between thumbnails.
pub const THUMB_PX: u32 = 96;
const GAP_PX: u32 = 4;

/// Where a code starts: the episode, the sample's time into it (s), its front frame.
type Start = (PathBuf, f64, RgbImage);

/// One row of the sheet.
#[derive(Debug, Clone, PartialEq)]
pub struct CodeRow {
    /// The level-1 code.
    pub code: u32,
    /// How many times it starts, and in how many episodes.
    pub starts: usize,
    pub episodes: usize,
    /// The starts shown, left to right: the episode and the time into it, s.
    pub shown: Vec<(PathBuf, f64)>,
}

/// The sheet: its rows and the PNG.
#[derive(Debug, Clone)]
pub struct CompareSheet {
    pub rows: Vec<CodeRow>,
    pub width: u32,
    pub height: u32,
    pub png: Vec<u8>,
}

impl CompareSheet {
    /// One line per row, for the terminal.
    pub fn legend(&self) -> String {
        let mut lines = vec![format!(
            "one row per level-1 skill code, the front camera where the code starts ({} px thumbnails):",
            THUMB_PX
        )];
        for (i, row) in self.rows.iter().enumerate() {
            let shown: Vec<String> = row
                .shown
                .iter()
                .map(|(path, t)| {
                    format!(
                        "{} {t:.1} s",
                        path.file_name()
                            .map(|n| n.to_string_lossy())
                            .unwrap_or_default()
                    )
                })
                .collect();
            lines.push(format!(
                "  row {}: code {} starts {} times in {} episodes; shown: {}",
                i + 1,
                row.code,
                row.starts,
                row.episodes,
                shown.join(", ")
            ));
        }
        lines.join("\n")
    }
}

/// The sheet of `tracks` (each episode's labels, by path), at most `per_code` thumbnails a
/// row. The frames come from the episodes through the dataset reader (the samples the labels
/// were made on, matched by stamp).
pub fn compare_sheet(
    tracks: &BTreeMap<PathBuf, SkillTrack>,
    per_code: usize,
    allow_damaged: bool,
) -> Result<CompareSheet, ReviewError> {
    let cfg = DatasetConfig {
        horizon: 1,
        front_size: Some((THUMB_PX, THUMB_PX)),
        wrist_size: Some((8, 8)),
        allow_damaged,
        ..DatasetConfig::default()
    };
    // Per code: per episode, its starts.
    let mut starts: BTreeMap<u32, Vec<Vec<Start>>> = BTreeMap::new();
    for (path, track) in tracks {
        let set = Dataset::load(std::slice::from_ref(path), &cfg)?;
        let Some(episode) = set.episodes.first() else {
            continue;
        };
        let by_stamp: HashMap<i64, usize> = episode
            .samples
            .iter()
            .enumerate()
            .map(|(k, s)| (s.stamp_ns, k))
            .collect();
        let mut previous = None;
        let mut mine: BTreeMap<u32, Vec<Start>> = BTreeMap::new();
        for (stamp, codes) in &track.samples {
            let Some(&code) = codes.first() else {
                continue;
            };
            if previous != Some(code)
                && let Some(&k) = by_stamp.get(stamp)
            {
                let s = &episode.samples[k];
                mine.entry(code)
                    .or_default()
                    .push((path.clone(), s.time_s, s.front.clone()));
            }
            previous = Some(code);
        }
        for (code, list) in mine {
            starts.entry(code).or_default().push(list);
        }
    }
    if starts.is_empty() {
        return Err(ReviewError::Usage(
            "--compare: no labelled samples matched the episodes' frames".into(),
        ));
    }
    let per_code = per_code.max(1);
    let mut rows = Vec::new();
    let mut thumbs: Vec<Vec<RgbImage>> = Vec::new();
    for (code, per_episode) in &starts {
        // Round robin over the episodes.
        let mut shown = Vec::new();
        let mut images = Vec::new();
        let mut round = 0;
        while shown.len() < per_code {
            let mut any = false;
            for list in per_episode {
                if let Some((path, t, img)) = list.get(round) {
                    any = true;
                    if shown.len() < per_code {
                        shown.push((path.clone(), *t));
                        images.push(img.clone());
                    }
                }
            }
            if !any {
                break;
            }
            round += 1;
        }
        rows.push(CodeRow {
            code: *code,
            starts: per_episode.iter().map(Vec::len).sum(),
            episodes: per_episode.len(),
            shown,
        });
        thumbs.push(images);
    }
    let cols = thumbs.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let width = GAP_PX + cols * (THUMB_PX + GAP_PX);
    let height = GAP_PX + rows.len() as u32 * (THUMB_PX + GAP_PX);
    let mut sheet = RgbImage::from_pixel(width, height, image::Rgb([40, 40, 40]));
    for (r, images) in thumbs.iter().enumerate() {
        for (c, img) in images.iter().enumerate() {
            let x0 = GAP_PX + c as u32 * (THUMB_PX + GAP_PX);
            let y0 = GAP_PX + r as u32 * (THUMB_PX + GAP_PX);
            for (x, y, p) in img.enumerate_pixels() {
                if x < THUMB_PX && y < THUMB_PX {
                    sheet.put_pixel(x0 + x, y0 + y, *p);
                }
            }
        }
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(
            sheet.as_raw(),
            width,
            height,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| ReviewError::Usage(format!("--compare: encoding the sheet: {e}")))?;
    Ok(CompareSheet {
        rows,
        width,
        height,
        png,
    })
}

/// Writes `sheet` to `out`.
pub fn write_sheet(sheet: &CompareSheet, out: &Path) -> Result<(), ReviewError> {
    std::fs::write(out, &sheet.png).map_err(|e| {
        ReviewError::from(RecordingError::Io {
            path: out.to_owned(),
            source: e,
        })
    })
}
