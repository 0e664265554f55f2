//! The shipped task family loads, lays out deterministically, and bad task files are refused
//! with the file and the field named.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashSet;

use fiveshot_tasks::{
    MAX_REACH_M, MIN_REACH_M, ObjectKind, ObjectSpec, PAPER_BOX_M, PAPER_YAW_DEG, Registry, Split,
    Task, Tier,
};

const GOOD: &str = r#"
id = "my_task"
split = "pretrain"
instructions = ["put the red block in the bowl"]
time_limit_s = 20

[[objects]]
name = "red_block"
kind = "block"
size_m = [0.04, 0.04, 0.04]
color = "red"
x_m = [0.22, 0.38]
y_m = [0.03, 0.2]
yaw_deg = [-45, 45]

[[objects]]
name = "bowl"
kind = "bowl"
size_m = [0.15, 0.05]
color = [0.9, 0.9, 0.9, 1.0]
x_m = [0.22, 0.38]
y_m = [-0.2, -0.05]

[[success]]
kind = "inside"
object = "red_block"
container = "bowl"

[expert]
skill = "pick_place"
object = "red_block"
target = "bowl"
"#;

#[test]
fn the_family_has_four_eval_tasks_and_twenty_pretraining_variants() {
    let registry = Registry::embedded().unwrap();
    let eval = registry.split(Split::Eval);
    let pretrain = registry.split(Split::Pretrain);
    assert_eq!(
        eval.len(),
        4,
        "{:?}",
        eval.iter().map(|t| t.id()).collect::<Vec<_>>()
    );
    assert!(pretrain.len() >= 20, "{} pretraining tasks", pretrain.len());
    // Four different skills among the evaluation tasks.
    let skills: HashSet<_> = eval
        .iter()
        .map(|t| std::mem::discriminant(&t.file.success[0]))
        .collect();
    assert_eq!(skills.len(), 4);
}

/// The scene of a task without placement: each object's kind, size and colour, and the goal.
fn signature(task: &Task) -> String {
    let mut objects: Vec<String> = task
        .kinds
        .iter()
        .zip(&task.rgba)
        .map(|(k, c)| format!("{k:?} {c:?}"))
        .collect();
    objects.sort();
    format!("{objects:?} {:?}", task.file.success)
}

#[test]
fn evaluation_scenes_are_not_in_the_pretraining_family() {
    let registry = Registry::embedded().unwrap();
    let eval: Vec<String> = registry
        .split(Split::Eval)
        .into_iter()
        .map(signature)
        .collect();
    for task in registry.split(Split::Pretrain) {
        assert!(
            !eval.contains(&signature(task)),
            "{} repeats an evaluation task's scene",
            task.id()
        );
        // Nor the same instruction.
        for e in registry.split(Split::Eval) {
            for i in &task.file.instructions {
                assert!(!e.file.instructions.contains(i), "{}: {i:?}", task.id());
            }
        }
    }
}

#[test]
fn layouts_are_deterministic_separated_and_reachable() {
    // The shipped family in both layout tiers.
    let wide = Registry::embedded().unwrap();
    let paper = wide.clone().in_tier(Tier::Paper);
    for task in wide.tasks().into_iter().chain(paper.tasks()) {
        let mut distinct = HashSet::new();
        for seed in 0..100 {
            let layout = task.layout(seed).unwrap();
            assert_eq!(
                layout,
                task.layout(seed).unwrap(),
                "{} seed {seed}",
                task.id()
            );
            distinct.insert(format!("{:?}", layout.objects[0].position_m));
            for (i, a) in layout.objects.iter().enumerate() {
                let r = a.position_m[0].hypot(a.position_m[1]);
                assert!(
                    (MIN_REACH_M..=MAX_REACH_M).contains(&r),
                    "{} seed {seed}: {} at {r} m",
                    task.id(),
                    a.name
                );
                assert!((a.position_m[2] - a.kind.rest_height_m()).abs() < 1e-12);
                for b in &layout.objects[i + 1..] {
                    let d = (a.position_m[0] - b.position_m[0])
                        .hypot(a.position_m[1] - b.position_m[1]);
                    let need = a.kind.footprint_radius_m()
                        + b.kind.footprint_radius_m()
                        + task.file.min_separation_m;
                    assert!(
                        d >= need,
                        "{} seed {seed}: {} and {} overlap",
                        task.id(),
                        a.name,
                        b.name
                    );
                }
            }
            assert!(task.file.instructions.contains(&layout.instruction));
        }
        assert!(
            distinct.len() > 90,
            "{}: seeds give the same scene",
            task.id()
        );
    }
}

#[test]
fn the_paper_tier_keeps_each_object_in_a_small_square_at_the_middle_of_its_range() {
    let wide = Registry::embedded().unwrap();
    let paper = wide.clone().in_tier(Tier::Paper);
    for task in paper.tasks() {
        let file_task = wide.task(task.id()).unwrap();
        assert_eq!(file_task.tier, Tier::Wide);
        assert_eq!(task.tier, Tier::Paper);
        let mut seen = vec![
            [
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY
            ];
            task.file.objects.len()
        ];
        for seed in 0..200 {
            let layout = task.layout(seed).unwrap();
            assert_eq!(layout.tier, Tier::Paper);
            for (i, o) in layout.objects.iter().enumerate() {
                let s = &mut seen[i];
                s[0] = s[0].min(o.position_m[0]);
                s[1] = s[1].max(o.position_m[0]);
                s[2] = s[2].min(o.position_m[1]);
                s[3] = s[3].max(o.position_m[1]);
            }
        }
        for (((t, place), wide_place), s) in task
            .file
            .objects
            .iter()
            .zip(task.placements())
            .zip(file_task.placements())
            .zip(&seen)
        {
            let what = format!("{} {}", task.id(), t.name);
            // The wide tier is the file as written.
            assert_eq!(
                (wide_place.x_m, wide_place.y_m, wide_place.yaw_deg),
                (t.x_m, t.y_m, t.yaw_deg),
                "{what}"
            );
            // Within the file's range, at most a 5 cm square, yaw within 10 degrees.
            for (narrow, range) in [(place.x_m, t.x_m), (place.y_m, t.y_m)] {
                assert!(
                    narrow[0] >= range[0] - 1e-12 && narrow[1] <= range[1] + 1e-12,
                    "{what}"
                );
                assert!(
                    narrow[1] - narrow[0] <= PAPER_BOX_M + 1e-12,
                    "{what}: {narrow:?}"
                );
            }
            let yaw_mid = (t.yaw_deg[0] + t.yaw_deg[1]) / 2.0;
            assert!(
                place.yaw_deg[0] >= yaw_mid - PAPER_YAW_DEG - 1e-12,
                "{what}"
            );
            assert!(
                place.yaw_deg[1] <= yaw_mid + PAPER_YAW_DEG + 1e-12,
                "{what}"
            );
            // Named objects sit at the middle of their ranges.
            if !t.distractor {
                let mid = |[lo, hi]: [f64; 2]| (lo + hi) / 2.0;
                assert!((mid(place.x_m) - mid(t.x_m)).abs() < 1e-12, "{what}");
                assert!((mid(place.y_m) - mid(t.y_m)).abs() < 1e-12, "{what}");
            }
            // The layouts stay inside the square and spread over it.
            assert!(
                s[0] >= place.x_m[0] && s[1] <= place.x_m[1],
                "{what}: x {s:?}"
            );
            assert!(
                s[2] >= place.y_m[0] && s[3] <= place.y_m[1],
                "{what}: y {s:?}"
            );
            assert!(
                s[1] - s[0] > 0.6 * (place.x_m[1] - place.x_m[0]),
                "{what}: x {s:?}"
            );
        }
    }
    // The distractors of the evaluation tasks make way: the green block of bowl_red_block no
    // longer stands at its range's middle, which the bowl's and the red block's squares crowd.
    let bowl = paper.task("bowl_red_block").unwrap();
    let green = bowl
        .file
        .objects
        .iter()
        .position(|o| o.name == "green_block")
        .unwrap();
    let g = bowl.placements()[green];
    assert!(
        ((g.y_m[0] + g.y_m[1]) / 2.0).abs() > 0.01
            || ((g.x_m[0] + g.x_m[1]) / 2.0 - 0.30).abs() > 0.01,
        "{g:?}"
    );
    // `tasks show` names the tier and the ranges.
    let text = fiveshot_tasks::cli::show(bowl, 3).unwrap();
    assert!(text.contains("paper tier"), "{text}");
    assert!(text.contains("range x 0.275..0.325"), "{text}");
}

fn error_of(text: &str) -> String {
    Task::from_toml(text, "tasks/broken.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_files_name_the_file_and_the_field() {
    assert!(Task::from_toml(GOOD, "good.toml").is_ok());
    let cases: &[(&str, &str, &str)] = &[
        (
            "time_limit_s = 20",
            "time_limit_s = 20\ncolour = \"red\"",
            "colour",
        ),
        (
            "kind = \"bowl\"",
            "kind = \"vase\"",
            "objects[1] (bowl).kind",
        ),
        (
            "size_m = [0.15, 0.05]",
            "size_m = [0.15]",
            "objects[1] (bowl).size_m",
        ),
        (
            "color = \"red\"",
            "color = \"crimson\"",
            "objects[0] (red_block).color",
        ),
        (
            "container = \"bowl\"",
            "container = \"red_block\"",
            "success[0].container",
        ),
        (
            "container = \"bowl\"",
            "container = \"cup\"",
            "success[0].container",
        ),
        ("target = \"bowl\"", "target = \"red_block\"", "expert"),
        (
            "x_m = [0.22, 0.38]\ny_m = [0.03",
            "x_m = [0.42, 0.5]\ny_m = [0.03",
            "reachable",
        ),
        (
            "x_m = [0.22, 0.38]\ny_m = [0.03",
            "x_m = [0.38, 0.22]\ny_m = [0.03",
            "x_m",
        ),
        ("name = \"bowl\"", "name = \"red_block\"", "appears twice"),
        ("split = \"pretrain\"", "split = \"test\"", "split"),
        ("skill = \"pick_place\"", "skill = \"juggle\"", "juggle"),
        ("time_limit_s = 20", "time_limit_s = -1", "time_limit_s"),
        // Finite but absurd numbers, which once passed and then panicked or broke MuJoCo.
        (
            "yaw_deg = [-45, 45]",
            "yaw_deg = [-1e308, 1e308]",
            "objects[0] (red_block).yaw_deg",
        ),
        (
            "color = \"red\"",
            "color = \"red\"\nmass_kg = 1e-9",
            "objects[0] (red_block).mass_kg",
        ),
        (
            "size_m = [0.15, 0.05]",
            "size_m = [0.4, 0.05]",
            "robot base",
        ),
        (
            "x_m = [0.22, 0.38]\ny_m = [0.03",
            "x_m = [-0.3, -0.2]\ny_m = [0.03",
            "leaves the table",
        ),
        (
            "time_limit_s = 20",
            "time_limit_s = 20\nmin_separation_m = 1e300",
            "min_separation_m",
        ),
    ];
    for (from, to, want) in cases {
        assert!(GOOD.contains(from), "{from}");
        let err = error_of(&GOOD.replacen(from, to, 1));
        assert!(err.starts_with("tasks/broken.toml: "), "{err}");
        assert!(err.contains(want), "{to:?}: {err}");
    }
}

#[test]
fn user_folders_load_and_clashing_ids_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("mine.toml"), GOOD).unwrap();
    std::fs::write(dir.path().join("notes.txt"), "not a task").unwrap();
    let mut registry = Registry::embedded().unwrap();
    registry.load_dir(dir.path()).unwrap();
    assert!(registry.get("my_task").is_some());
    let clash = GOOD.replace("my_task", "bowl_red_block");
    std::fs::write(dir.path().join("z_clash.toml"), clash).unwrap();
    let err = Registry::embedded()
        .unwrap()
        .load_dir(dir.path())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("z_clash.toml") && err.contains("embedded:tasks/eval/bowl_red_block.toml"),
        "{err}"
    );
    let err = Registry::embedded()
        .unwrap()
        .task("nope")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("nope") && err.contains("press_red_button"),
        "{err}"
    );
}

#[test]
fn scene_objects_as_json_refuse_unknown_fields() {
    let good = r#"{"name": "cube", "kind": "block", "size_m": [0.04, 0.04, 0.04],
        "rgba": [1, 0, 0, 1], "mass_kg": 0.05, "position_m": [0.3, 0, 0.02], "yaw_rad": 0}"#;
    let spec: ObjectSpec = serde_json::from_str(good).unwrap();
    assert_eq!(spec.kind, ObjectKind::Block { size_m: [0.04; 3] });
    let bad = good.replace("\"yaw_rad\"", "\"yaw_deg\"");
    let err = serde_json::from_str::<ObjectSpec>(&bad)
        .unwrap_err()
        .to_string();
    assert!(err.contains("yaw"), "{err}");
}

/// The objects an expert handles: (role, object name).
fn handled(task: &Task) -> Vec<(&'static str, String)> {
    use fiveshot_tasks::ExpertSpec;
    match &task.file.expert {
        ExpertSpec::PickPlace { object, target } => {
            vec![("object", object.clone()), ("target", target.clone())]
        }
        ExpertSpec::Push { object, zone } => {
            vec![("object", object.clone()), ("target", zone.clone())]
        }
        ExpertSpec::Press { button } => vec![("object", button.clone())],
        ExpertSpec::PickLift { object, .. } => vec![("object", object.clone())],
    }
}

fn skill(task: &Task) -> String {
    serde_json::to_value(&task.file.expert).unwrap()["skill"]
        .as_str()
        .unwrap()
        .to_owned()
}

#[test]
fn pretraining_layouts_cover_every_evaluation_layout() {
    // For each evaluation task, some pretraining task of the same skill places its object (and
    // its target) over ranges that contain the evaluation task's: Stage I sees every position
    // an evaluation scene can put them in.
    let registry = Registry::embedded().unwrap();
    let range = |task: &Task, name: &str| {
        let o = task.file.objects.iter().find(|o| o.name == name).unwrap();
        (o.x_m, o.y_m)
    };
    let contains = |outer: ([f64; 2], [f64; 2]), inner: ([f64; 2], [f64; 2])| {
        outer.0[0] <= inner.0[0]
            && outer.0[1] >= inner.0[1]
            && outer.1[0] <= inner.1[0]
            && outer.1[1] >= inner.1[1]
    };
    for e in registry.split(Split::Eval) {
        for (role, name) in handled(e) {
            let covered = registry
                .split(Split::Pretrain)
                .into_iter()
                .filter(|p| skill(p) == skill(e))
                .any(|p| {
                    handled(p)
                        .iter()
                        .any(|(r, n)| *r == role && contains(range(p, n), range(e, &name)))
                });
            assert!(
                covered,
                "{}: no pretraining task covers its {role} {name}",
                e.id()
            );
        }
    }
}

#[test]
fn seed_ranges_that_overflow_are_refused() {
    assert_eq!(fiveshot_tasks::seed_range(5, 3, "--seed").unwrap(), 5..8);
    let err = fiveshot_tasks::seed_range(u64::MAX, 1, "--seed").unwrap_err();
    assert!(
        err.contains("--seed") && err.contains("largest seed"),
        "{err}"
    );
}
