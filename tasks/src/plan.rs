//! Planned demonstration layouts and what a set of demonstrations covers.
//!
//! Five-shot policies succeed where an evaluation layout is near one of the five
//! demonstrations and fail 60 mm or more away from all of them (docs/RESULTS.md, "Coverage").
//! The distance is the results bench's: between two layouts, the largest planar displacement of
//! the task's named objects (distractors left out); from a layout to a set of demonstrations,
//! the smallest such distance. [`coverage`] measures, over a fixed sample of the task's layout
//! space, the share within a radius of a demonstration; [`plan`] picks demonstration layouts
//! that cover the space: greedily, the candidate that most lowers the mean distance from the
//! space to its nearest demonstration (a k-median design), given the layouts already recorded.
//!
//! Every planned layout is a seeded layout of the task (a candidate seed), so the simulator,
//! the expert and teleop lay it out from its seed as they lay out any other.

use std::ops::Range;

use image::ImageEncoder;

use crate::spec::{Layout, Task, TaskError};

/// The seeds of the layout sample the planner optimises over (never demonstration, evaluation,
/// validation or corpus seeds).
pub const PLAN_REFERENCE_SEEDS: Range<u64> = 3_000_000..3_001_000;
/// The seeds of the layout sample coverage is reported on: apart from the planner's, so a
/// planned set is not scored on the sample it was fitted to.
pub const COVERAGE_SEEDS: Range<u64> = 3_100_000..3_101_000;
/// How many candidate seeds the planner chooses from by default.
pub const PLAN_CANDIDATES: u64 = 512;
/// The coverage radii reported, m.
pub const COVERAGE_RADII_M: [f64; 3] = [0.02, 0.04, 0.06];

/// Planar positions of a task's named (non-distractor) objects in a layout, in file order.
fn named_positions(task: &Task, layout: &Layout) -> Vec<[f64; 2]> {
    task.file
        .objects
        .iter()
        .zip(&layout.objects)
        .filter(|(t, _)| !t.distractor)
        .map(|(_, o)| [o.position_m[0], o.position_m[1]])
        .collect()
}

fn distance(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
        .fold(0.0, f64::max)
}

/// The distance between two layouts of `task`, m: the largest planar displacement of its named
/// objects (the results bench's metric).
pub fn layout_distance_m(task: &Task, a: &Layout, b: &Layout) -> f64 {
    distance(&named_positions(task, a), &named_positions(task, b))
}

/// The distance from `layout` to the nearest of `demos`, m (infinite without demos).
pub fn nearest_m(task: &Task, layout: &Layout, demos: &[Layout]) -> f64 {
    let p = named_positions(task, layout);
    demos
        .iter()
        .map(|d| distance(&p, &named_positions(task, d)))
        .fold(f64::INFINITY, f64::min)
}

/// What a set of demonstration layouts covers of a task's layout space.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Coverage {
    /// Layouts of the sample ([`COVERAGE_SEEDS`]).
    pub layouts: usize,
    /// `(radius m, share)`: the share of the sample within the radius of a demonstration.
    pub within: Vec<(f64, f64)>,
    pub mean_nearest_m: f64,
    pub max_nearest_m: f64,
}

impl Coverage {
    /// The share within `radius_m` (one of the reported radii).
    pub fn share_within(&self, radius_m: f64) -> Option<f64> {
        self.within
            .iter()
            .find(|(r, _)| (r - radius_m).abs() < 1e-9)
            .map(|&(_, s)| s)
    }
}

fn layouts(task: &Task, seeds: Range<u64>) -> Result<Vec<Vec<[f64; 2]>>, TaskError> {
    seeds
        .map(|s| task.layout(s).map(|l| named_positions(task, &l)))
        .collect()
}

/// Coverage of `demos` over the task's layout sample [`COVERAGE_SEEDS`], at
/// [`COVERAGE_RADII_M`].
pub fn coverage(task: &Task, demos: &[Layout]) -> Result<Coverage, TaskError> {
    let sample = layouts(task, COVERAGE_SEEDS)?;
    let demos: Vec<Vec<[f64; 2]>> = demos.iter().map(|d| named_positions(task, d)).collect();
    let nearest: Vec<f64> = sample
        .iter()
        .map(|p| {
            demos
                .iter()
                .map(|d| distance(p, d))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let n = nearest.len().max(1) as f64;
    Ok(Coverage {
        layouts: nearest.len(),
        within: COVERAGE_RADII_M
            .iter()
            .map(|&r| (r, nearest.iter().filter(|&&d| d <= r).count() as f64 / n))
            .collect(),
        mean_nearest_m: nearest.iter().sum::<f64>() / n,
        max_nearest_m: nearest.iter().copied().fold(0.0, f64::max),
    })
}

/// `count` demonstration layouts for `task` chosen from the seeds `candidates`, given the
/// layouts already `recorded`: each the candidate that most lowers the mean distance from the
/// planner's layout sample ([`PLAN_REFERENCE_SEEDS`]) to its nearest demonstration (ties: the
/// lower seed). Deterministic for given arguments.
pub fn plan(
    task: &Task,
    count: usize,
    candidates: Range<u64>,
    recorded: &[Layout],
) -> Result<Vec<Layout>, TaskError> {
    let reference = layouts(task, PLAN_REFERENCE_SEEDS)?;
    let candidate_layouts: Vec<Layout> = candidates
        .map(|s| task.layout(s))
        .collect::<Result<_, _>>()?;
    let candidate_pos: Vec<Vec<[f64; 2]>> = candidate_layouts
        .iter()
        .map(|l| named_positions(task, l))
        .collect();
    // Distances from every candidate to every reference layout.
    let dist: Vec<Vec<f64>> = candidate_pos
        .iter()
        .map(|c| reference.iter().map(|r| distance(c, r)).collect())
        .collect();
    // Each reference layout's distance to its nearest recorded demonstration.
    let recorded_pos: Vec<Vec<[f64; 2]>> =
        recorded.iter().map(|d| named_positions(task, d)).collect();
    let recorded_nearest: Vec<f64> = reference
        .iter()
        .map(|r| {
            recorded_pos
                .iter()
                .map(|d| distance(r, d))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let mut nearest = recorded_nearest.clone();
    let mut chosen: Vec<usize> = Vec::with_capacity(count);
    for _ in 0..count {
        let mut best: Option<(f64, usize)> = None;
        for (i, row) in dist.iter().enumerate() {
            if chosen.contains(&i) {
                continue;
            }
            let total: f64 = row.iter().zip(&nearest).map(|(&d, &n)| d.min(n)).sum();
            if best.is_none_or(|(b, _)| total < b) {
                best = Some((total, i));
            }
        }
        let Some((_, i)) = best else { break };
        for (n, &d) in nearest.iter_mut().zip(&dist[i]) {
            *n = n.min(d);
        }
        chosen.push(i);
    }
    // Then swaps (as PAM refines k-medoids): replace a chosen layout by a candidate while that
    // lowers the total distance, a few passes at most.
    let total_without = |chosen: &[usize], skip: usize| -> Vec<f64> {
        recorded_nearest
            .iter()
            .enumerate()
            .map(|(r, &n)| {
                chosen
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != skip)
                    .map(|(_, &c)| dist[c][r])
                    .fold(n, f64::min)
            })
            .collect()
    };
    for _pass in 0..3 {
        let mut improved = false;
        for j in 0..chosen.len() {
            let without = total_without(&chosen, j);
            let current: f64 = without
                .iter()
                .zip(&dist[chosen[j]])
                .map(|(&n, &d)| n.min(d))
                .sum();
            let mut best = (current, chosen[j]);
            for (i, row) in dist.iter().enumerate() {
                if chosen.contains(&i) {
                    continue;
                }
                let total: f64 = without.iter().zip(row).map(|(&n, &d)| n.min(d)).sum();
                if total < best.0 - 1e-12 {
                    best = (total, i);
                }
            }
            if best.1 != chosen[j] {
                chosen[j] = best.1;
                improved = true;
            }
        }
        if !improved {
            break;
        }
    }
    Ok(chosen
        .into_iter()
        .map(|i| candidate_layouts[i].clone())
        .collect())
}

/// The coverage summary `fiveshot episodes coverage` and `fiveshot adapt` print for
/// demonstrations of `task` on the layouts of `seeds`, and a warning when under half the space
/// lies within 40 mm of one, naming where the uncovered layouts put each named object (their
/// mean position).
pub fn coverage_summary(task: &Task, seeds: &[u64]) -> Result<(String, Option<String>), TaskError> {
    let demos: Vec<Layout> = seeds
        .iter()
        .map(|&s| task.layout(s))
        .collect::<Result<_, _>>()?;
    let c = coverage(task, &demos)?;
    let share = |r: f64| 100.0 * c.share_within(r).unwrap_or(0.0);
    let text = format!(
        "{}: {} demonstration layouts cover {:.0}% of the task's layout space within 20 mm, {:.0}% within 40 mm, {:.0}% within 60 mm (mean distance to the nearest {:.0} mm)",
        task.id(),
        demos.len(),
        share(0.02),
        share(0.04),
        share(0.06),
        c.mean_nearest_m * 1e3
    );
    if c.share_within(0.04).unwrap_or(0.0) >= 0.5 {
        return Ok((text, None));
    }
    // Where coverage is worst: per named object, its placement range cut into 3 x 3 cells, the
    // cell holding the most uncovered layouts of the sample.
    let named: Vec<(usize, &crate::spec::ObjectTemplate, crate::spec::Placement)> = task
        .file
        .objects
        .iter()
        .zip(task.placements())
        .enumerate()
        .filter(|(_, (o, _))| !o.distractor)
        .map(|(i, (o, place))| (i, o, *place))
        .collect();
    let mut cells = vec![[[0usize; 2]; 9]; named.len()];
    let cell = |v: f64, [lo, hi]: [f64; 2]| -> usize {
        if hi > lo {
            (((v - lo) / (hi - lo) * 3.0).floor() as i64).clamp(0, 2) as usize
        } else {
            0
        }
    };
    for seed in COVERAGE_SEEDS {
        let layout = task.layout(seed)?;
        let uncovered = usize::from(nearest_m(task, &layout, &demos) > 0.04);
        for (k, (i, _, place)) in named.iter().enumerate() {
            let p = layout.objects[*i].position_m;
            let c = cell(p[0], place.x_m) * 3 + cell(p[1], place.y_m);
            cells[k][c][0] += uncovered;
            cells[k][c][1] += 1;
        }
    }
    let places: Vec<String> = named
        .iter()
        .zip(&cells)
        .filter_map(|((_, t, place), counts)| {
            let (c, [bad, all]) = counts
                .iter()
                .copied()
                .enumerate()
                .max_by_key(|(_, [bad, _])| *bad)?;
            let span = |[lo, hi]: [f64; 2], k: usize| {
                let w = (hi - lo) / 3.0;
                format!(
                    "{:.0}-{:.0} mm",
                    (lo + w * k as f64) * 1e3,
                    (lo + w * (k + 1) as f64) * 1e3
                )
            };
            Some(format!(
                "{} at x {}, y {} ({bad} of {all} layouts there uncovered)",
                t.name,
                span(place.x_m, c / 3),
                span(place.y_m, c % 3)
            ))
        })
        .collect();
    let warning = format!(
        "only {:.0}% of {}'s layouts lie within 40 mm of a demonstration: policies fail far from every demonstration. Least covered: {}; `fiveshot tasks plan {}{} --recorded {}` suggests where to record next",
        share(0.04),
        task.id(),
        places.join(", "),
        task.id(),
        match task.tier {
            crate::Tier::Wide => String::new(),
            tier => format!(" --tier {tier}"),
        },
        seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(",")
    );
    Ok((text, Some(warning)))
}

/// Where a set of demonstrations covers a task's layout space, one panel per named object: at
/// each position of the object's placement range, the share of the task's layout sample
/// ([`COVERAGE_SEEDS`]) that lies within `radius_m` of a demonstration (the bench's metric)
/// once that object is moved there, the other objects where the sample has them.
#[derive(Clone, Debug, PartialEq)]
pub struct CoverageMap {
    pub task: String,
    pub radius_m: f64,
    /// Size of one cell, m.
    pub cell_m: f64,
    pub panels: Vec<CoveragePanel>,
}

/// One named object's map: `cols` cells along x (low to high), `rows` along y (high to low,
/// a plan view with x to the right and y up), row-major in `share`.
#[derive(Clone, Debug, PartialEq)]
pub struct CoveragePanel {
    pub object: String,
    pub x_m: [f64; 2],
    pub y_m: [f64; 2],
    pub cols: usize,
    pub rows: usize,
    pub share: Vec<f64>,
    /// The object's position in each demonstration.
    pub demos: Vec<[f64; 2]>,
}

impl CoveragePanel {
    /// The centre of cell `(col, row)`, m.
    pub fn cell_centre(&self, col: usize, row: usize) -> [f64; 2] {
        let dx = (self.x_m[1] - self.x_m[0]) / self.cols as f64;
        let dy = (self.y_m[1] - self.y_m[0]) / self.rows as f64;
        [
            self.x_m[0] + (col as f64 + 0.5) * dx,
            self.y_m[1] - (row as f64 + 0.5) * dy,
        ]
    }
}

/// The cell size a [`CoverageMap`] of `task` is drawn at: about 40 cells across its widest
/// placement range (1.25 mm on the paper tier's 5 cm, 4 mm on the wide tier's 16-17 cm), at
/// most 5 mm.
pub fn coverage_cell_m(task: &Task) -> f64 {
    let extent = task
        .placements()
        .iter()
        .map(|p| (p.x_m[1] - p.x_m[0]).max(p.y_m[1] - p.y_m[0]))
        .fold(0.0, f64::max);
    (extent / 40.0).clamp(0.001, 0.005)
}

/// The [`CoverageMap`] of `demos` at `radius_m`, in cells of about `cell_m`.
pub fn coverage_map(
    task: &Task,
    demos: &[Layout],
    radius_m: f64,
    cell_m: f64,
) -> Result<CoverageMap, TaskError> {
    let sample = layouts(task, COVERAGE_SEEDS)?;
    let demo_pos: Vec<Vec<[f64; 2]>> = demos.iter().map(|d| named_positions(task, d)).collect();
    let named: Vec<(&crate::spec::ObjectTemplate, &crate::spec::Placement)> = task
        .file
        .objects
        .iter()
        .zip(task.placements())
        .filter(|(o, _)| !o.distractor)
        .collect();
    let mut panels = Vec::new();
    for (k, (object, place)) in named.iter().enumerate() {
        // A sample layout with object k moved to p is within the radius of demonstration d
        // iff its other objects are (`others`) and p is within the radius of d's object k. So
        // per sample layout, the set of demonstrations its other objects are near (a bit
        // mask), counted by set.
        let mut by_set: std::collections::BTreeMap<u128, usize> = Default::default();
        for layout in &sample {
            let mut set = 0u128;
            for (i, d) in demo_pos.iter().take(128).enumerate() {
                let others = layout
                    .iter()
                    .zip(d)
                    .enumerate()
                    .filter(|(j, _)| *j != k)
                    .map(|(_, (p, q))| (p[0] - q[0]).hypot(p[1] - q[1]))
                    .fold(0.0, f64::max);
                if others <= radius_m {
                    set |= 1 << i;
                }
            }
            *by_set.entry(set).or_default() += 1;
        }
        let cells = |[lo, hi]: [f64; 2]| (((hi - lo) / cell_m).round() as usize).max(1);
        let (cols, rows) = (cells(place.x_m), cells(place.y_m));
        let mut panel = CoveragePanel {
            object: object.name.clone(),
            x_m: place.x_m,
            y_m: place.y_m,
            cols,
            rows,
            share: Vec::with_capacity(cols * rows),
            demos: demo_pos.iter().map(|d| d[k]).collect(),
        };
        for row in 0..rows {
            for col in 0..cols {
                let p = panel.cell_centre(col, row);
                let near = panel
                    .demos
                    .iter()
                    .take(128)
                    .enumerate()
                    .filter(|(_, q)| (p[0] - q[0]).hypot(p[1] - q[1]) <= radius_m)
                    .fold(0u128, |m, (i, _)| m | 1 << i);
                let covered: usize = by_set
                    .iter()
                    .filter(|(set, _)| *set & near != 0)
                    .map(|(_, n)| n)
                    .sum();
                panel
                    .share
                    .push(covered as f64 / sample.len().max(1) as f64);
            }
        }
        panels.push(panel);
    }
    Ok(CoverageMap {
        task: task.id().to_owned(),
        radius_m,
        cell_m,
        panels,
    })
}

/// Pixels per cell of [`CoverageMap::to_png`], and the gap between panels.
const PNG_CELL_PX: u32 = 4;
const PNG_GAP_PX: u32 = 16;

impl CoverageMap {
    /// The picture: the panels side by side on white, each cell shaded from light grey (no
    /// layout covered) to green (every layout covered), each demonstration's object a black dot
    /// with a ring of the radius.
    pub fn to_png(&self) -> Result<Vec<u8>, image::ImageError> {
        let width: u32 = self
            .panels
            .iter()
            .map(|p| p.cols as u32 * PNG_CELL_PX + PNG_GAP_PX)
            .sum::<u32>()
            + PNG_GAP_PX;
        let height = self
            .panels
            .iter()
            .map(|p| p.rows as u32 * PNG_CELL_PX)
            .max()
            .unwrap_or(0)
            + 2 * PNG_GAP_PX;
        let mut img =
            image::RgbImage::from_pixel(width.max(1), height.max(1), image::Rgb([255; 3]));
        let mut left = PNG_GAP_PX;
        for panel in &self.panels {
            let px_per_m = f64::from(PNG_CELL_PX) / self.cell_m;
            for row in 0..panel.rows {
                for col in 0..panel.cols {
                    let s = panel.share[row * panel.cols + col].clamp(0.0, 1.0);
                    let mix = |a: f64, b: f64| (a + (b - a) * s).round() as u8;
                    let colour =
                        image::Rgb([mix(225.0, 20.0), mix(225.0, 150.0), mix(225.0, 70.0)]);
                    for dy in 0..PNG_CELL_PX {
                        for dx in 0..PNG_CELL_PX {
                            img.put_pixel(
                                left + col as u32 * PNG_CELL_PX + dx,
                                PNG_GAP_PX + row as u32 * PNG_CELL_PX + dy,
                                colour,
                            );
                        }
                    }
                }
            }
            // Demonstrations: a dot, and the radius as a ring, clipped to the panel.
            let (w, h) = (
                panel.cols as u32 * PNG_CELL_PX,
                panel.rows as u32 * PNG_CELL_PX,
            );
            for d in &panel.demos {
                let cx = (d[0] - panel.x_m[0]) * px_per_m;
                let cy = (panel.y_m[1] - d[1]) * px_per_m;
                let ring = self.radius_m * px_per_m;
                for y in 0..h {
                    for x in 0..w {
                        let r = (f64::from(x) + 0.5 - cx).hypot(f64::from(y) + 0.5 - cy);
                        if r <= 2.5 || (r - ring).abs() <= 0.6 {
                            img.put_pixel(left + x, PNG_GAP_PX + y, image::Rgb([0, 0, 0]));
                        }
                    }
                }
            }
            left += w + PNG_GAP_PX;
        }
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out).write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )?;
        Ok(out)
    }

    /// One line per panel: which object, its range, where it is least covered.
    pub fn legend(&self) -> String {
        let mut lines = vec![format!(
            "{}: share of layouts within {:.0} mm of a demonstration, per named object moved over its range (panels left to right; x to the right, y up; {:.1} mm cells; black: the demonstrations, ring: {:.0} mm)",
            self.task,
            self.radius_m * 1e3,
            self.cell_m * 1e3,
            self.radius_m * 1e3
        )];
        for p in &self.panels {
            let (worst, share) = p
                .share
                .iter()
                .enumerate()
                .min_by(|a, b| a.1.total_cmp(b.1))
                .map(|(i, s)| (p.cell_centre(i % p.cols, i / p.cols), *s))
                .unwrap_or(([0.0; 2], 0.0));
            lines.push(format!(
                "  {}: x {:.0}-{:.0} mm, y {:.0}-{:.0} mm; least covered at ({:.0}, {:.0}) mm: {:.0}%",
                p.object,
                p.x_m[0] * 1e3,
                p.x_m[1] * 1e3,
                p.y_m[0] * 1e3,
                p.y_m[1] * 1e3,
                worst[0] * 1e3,
                worst[1] * 1e3,
                share * 100.0
            ));
        }
        lines.join("\n")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Registry;

    /// On every evaluation task, five planned layouts cover the held-out layout sample better
    /// than five random ones: a mean distance to the nearest demonstration at least 10% below
    /// the average of 20 random sets of five (consecutive seeds, as the results bench takes its
    /// demonstrations), below the bench's own set (seeds 1,000,000-1,000,004), and at least its
    /// share within 40 mm.
    #[test]
    fn planned_layouts_cover_more_than_random_seeds() {
        let registry = Registry::embedded().unwrap();
        let base = 1_000_000;
        for task in registry.split(crate::Split::Eval) {
            let planned = plan(task, 5, base..base + PLAN_CANDIDATES, &[]).unwrap();
            let p = coverage(task, &planned).unwrap();
            let random = |first: u64| {
                let set: Vec<Layout> = (first..first + 5)
                    .map(|s| task.layout(s).unwrap())
                    .collect();
                coverage(task, &set).unwrap()
            };
            let bench = random(base);
            let mean_random = (0..20)
                .map(|k| random(base + 5 * k).mean_nearest_m)
                .sum::<f64>()
                / 20.0;
            eprintln!(
                "{}: mean nearest planned {:.1} mm, random sets {:.1} mm, the bench's {:.1} mm; within 40 mm {:.3} vs {:.3}",
                task.id(),
                p.mean_nearest_m * 1e3,
                mean_random * 1e3,
                bench.mean_nearest_m * 1e3,
                p.share_within(0.04).unwrap(),
                bench.share_within(0.04).unwrap()
            );
            assert!(p.mean_nearest_m <= 0.9 * mean_random, "{}", task.id());
            assert!(p.mean_nearest_m < bench.mean_nearest_m, "{}", task.id());
            assert!(
                p.share_within(0.04) >= bench.share_within(0.04),
                "{}: {p:?} vs {bench:?}",
                task.id()
            );
            // Deterministic, and distinct layouts.
            assert_eq!(
                plan(task, 5, base..base + PLAN_CANDIDATES, &[]).unwrap(),
                planned
            );
            let mut seeds: Vec<u64> = planned.iter().map(|l| l.seed).collect();
            seeds.sort_unstable();
            seeds.dedup();
            assert_eq!(seeds.len(), 5);
        }
    }

    /// Two demonstrations cover little: the summary warns and names the region; a planned set
    /// of 60 covers more than half and does not.
    #[test]
    fn the_summary_warns_when_demonstrations_cover_under_half() {
        let registry = Registry::embedded().unwrap();
        let task = registry.task("bowl_red_block").unwrap();
        let (text, warning) = coverage_summary(task, &[1_000_000, 1_000_001]).unwrap();
        assert!(text.contains("2 demonstration layouts cover"), "{text}");
        let warning = warning.unwrap();
        assert!(
            warning.contains("red_block at x") && warning.contains("bowl at x"),
            "{warning}"
        );
        let seeds: Vec<u64> = plan(task, 60, 1_000_000..1_000_512, &[])
            .unwrap()
            .iter()
            .map(|l| l.seed)
            .collect();
        let (text, warning) = coverage_summary(task, &seeds).unwrap();
        assert!(warning.is_none(), "{text}");
        // In the paper tier (5 x 5 cm squares) one demonstration already lies within 40 mm of
        // most layouts: the summary is of the tier's layouts, not the file's ranges.
        let paper = task.in_tier(crate::Tier::Paper);
        let (text, warning) = coverage_summary(&paper, &[1_000_000]).unwrap();
        assert!(warning.is_none(), "{text}");
        let c = coverage(&paper, &[paper.layout(1_000_000).unwrap()]).unwrap();
        assert!(c.share_within(0.04).unwrap() > 0.5, "{text}");
    }

    /// Layouts already recorded count: the next planned one goes where they are not.
    #[test]
    fn the_next_layout_avoids_the_recorded_ones() {
        let registry = Registry::embedded().unwrap();
        let task = registry.task("bowl_red_block").unwrap();
        let base = 1_000_000;
        let first = plan(task, 3, base..base + 128, &[]).unwrap();
        let next = plan(task, 1, base..base + 128, &first).unwrap();
        assert!(!first.contains(&next[0]));
        let gap = nearest_m(task, &next[0], &first);
        assert!(
            gap > 0.03,
            "the fourth layout is {:.1} mm from the first three",
            gap * 1e3
        );
        // The distance is the largest displacement of the named objects.
        assert_eq!(layout_distance_m(task, &first[0], &first[0]), 0.0);
    }

    /// The map is the coverage metric seen per object: no layout is covered with the object
    /// farther than the radius from every demonstration's, the demonstrations' own cells are,
    /// and the picture has one panel per named object with the demonstrations drawn.
    #[test]
    fn the_coverage_map_is_covered_near_the_demonstrations_only() {
        let registry = Registry::embedded().unwrap();
        let task = registry.task("bowl_red_block").unwrap().clone();
        let demos: Vec<Layout> = (1_000_000..1_000_005)
            .map(|s| task.layout(s).unwrap())
            .collect();
        let map = coverage_map(&task, &demos, 0.04, 0.005).unwrap();
        let named = task.file.objects.iter().filter(|o| !o.distractor).count();
        assert_eq!(map.panels.len(), named);
        let mut anywhere_covered = false;
        for panel in &map.panels {
            assert_eq!(panel.share.len(), panel.cols * panel.rows);
            assert_eq!(
                panel.cols,
                ((panel.x_m[1] - panel.x_m[0]) / 0.005).round() as usize
            );
            let mut far = 0;
            for row in 0..panel.rows {
                for col in 0..panel.cols {
                    let p = panel.cell_centre(col, row);
                    let s = panel.share[row * panel.cols + col];
                    assert!((0.0..=1.0).contains(&s));
                    let nearest = panel
                        .demos
                        .iter()
                        .map(|q| (p[0] - q[0]).hypot(p[1] - q[1]))
                        .fold(f64::INFINITY, f64::min);
                    if nearest > 0.04 {
                        assert_eq!(s, 0.0, "{} at {p:?}", panel.object);
                        far += 1;
                    }
                    anywhere_covered |= s > 0.0;
                }
            }
            // The wide tier's 16 x 17 cm range is not all within 40 mm of five points.
            assert!(far > 0, "{}", panel.object);
        }
        assert!(anywhere_covered);

        let png = map.to_png().unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        let expected_w: u32 = map
            .panels
            .iter()
            .map(|p| p.cols as u32 * PNG_CELL_PX + PNG_GAP_PX)
            .sum::<u32>()
            + PNG_GAP_PX;
        assert_eq!(img.width(), expected_w);
        // The first demonstration's object in the first panel is a black dot.
        let p = &map.panels[0];
        let d = p.demos[0];
        let px_per_m = f64::from(PNG_CELL_PX) / map.cell_m;
        let x = PNG_GAP_PX + ((d[0] - p.x_m[0]) * px_per_m) as u32;
        let y = PNG_GAP_PX + ((p.y_m[1] - d[1]) * px_per_m) as u32;
        assert_eq!(img.get_pixel(x, y).0, [0, 0, 0]);
        assert!(map.legend().contains(&p.object));
    }
}
