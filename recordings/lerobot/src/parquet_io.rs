//! The dataset's tables and metadata files: `meta/info.json`, `meta/stats.json`,
//! `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet` and
//! `data/chunk-000/file-000.parquet`, with the Arrow types LeRobot's own writer produces.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use arrow_array::builder::{
    FixedSizeListBuilder, Float32Builder, Float64Builder, Int64Builder, ListBuilder, StringBuilder,
};
use arrow_array::{ArrayRef, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use crate::stats::{ChannelHistogram, Stats};
use crate::{ACTION_NAMES, CAMERAS, CODEBASE_VERSION, Codec, state_names};

/// One frame's row of the data table.
#[derive(Clone, Debug, PartialEq)]
pub struct DataRow {
    pub timestamp: f32,
    pub frame_index: i64,
    pub episode_index: i64,
    pub index: i64,
    pub task_index: i64,
    /// Joint positions (rad) then gripper opening (m): [`state_names`].
    pub state: Vec<f32>,
    /// [`ACTION_NAMES`].
    pub action: Vec<f32>,
}

/// One episode's row of the episode table.
#[derive(Clone, Debug)]
pub struct EpisodeRow {
    pub episode_index: i64,
    pub task: String,
    pub length: i64,
    pub dataset_from_index: i64,
    pub dataset_to_index: i64,
    /// Per camera ([`CAMERAS`] order): where the episode starts and ends in the camera's MP4, s.
    pub video_from_timestamp: Vec<f64>,
    pub video_to_timestamp: Vec<f64>,
    /// Per camera: the episode's pixel histograms, for its image statistics.
    pub image_histograms: Vec<ChannelHistogram>,
    /// The episode file it came from (for errors and the export summary).
    pub source: PathBuf,
}

/// What `info.json` says beyond the tables.
#[derive(Debug)]
pub struct Meta<'a> {
    pub fps: u32,
    pub robot_type: &'a str,
    pub tasks: &'a [String],
    /// Per camera: (width, height).
    pub image_sizes: &'a BTreeMap<String, (u32, u32)>,
    pub codec: Codec,
}

/// LeRobot's file size targets (it rolls to a new file past them; one export stays in one file
/// per table and camera unless it is larger, see docs/LEROBOT.md).
const CHUNKS_SIZE: u32 = 1000;
const DATA_FILES_SIZE_IN_MB: u32 = 100;
const VIDEO_FILES_SIZE_IN_MB: u32 = 200;

pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

fn image_key(camera: &str) -> String {
    format!("observation.images.{camera}")
}

/// Writes the tables and the metadata files of a dataset whose videos are already written.
pub fn write_dataset(
    out: &Path,
    meta: &Meta<'_>,
    data: &[DataRow],
    episodes: &[EpisodeRow],
) -> anyhow::Result<()> {
    let stats = FeatureStats::of(data, episodes);
    write_parquet(
        &out.join("data/chunk-000/file-000.parquet"),
        &data_batch(data, meta)?,
    )?;
    write_parquet(&out.join("meta/tasks.parquet"), &tasks_batch(meta.tasks)?)?;
    write_parquet(
        &out.join("meta/episodes/chunk-000/file-000.parquet"),
        &episodes_batch(data, episodes)?,
    )?;
    write_json(&out.join("meta/stats.json"), &stats.dataset_json())?;
    write_json(
        &out.join("meta/info.json"),
        &info_json(meta, data.len(), episodes.len()),
    )
}

fn write_json(path: &Path, value: &Value) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut writer = ArrowWriter::try_new(file, batch.schema(), Some(props))
        .with_context(|| format!("{}: parquet writer", path.display()))?;
    writer
        .write(batch)
        .with_context(|| format!("writing {}", path.display()))?;
    writer
        .close()
        .with_context(|| format!("closing {}", path.display()))?;
    Ok(())
}

/// A `FixedSizeList<Float32>[n]` column (the `Sequence(length=n)` of LeRobot's features).
fn fixed_f32(rows: impl Iterator<Item = Vec<f32>>, n: usize) -> anyhow::Result<ArrayRef> {
    let mut b = FixedSizeListBuilder::new(Float32Builder::new(), n as i32);
    for (i, row) in rows.enumerate() {
        anyhow::ensure!(
            row.len() == n,
            "row {i} has {} values, the feature {n}",
            row.len()
        );
        b.values().append_slice(&row);
        b.append(true);
    }
    Ok(Arc::new(b.finish()))
}

fn data_batch(data: &[DataRow], meta: &Meta<'_>) -> anyhow::Result<RecordBatch> {
    let state_dim = state_names().len();
    let columns: Vec<(&str, ArrayRef)> = vec![
        (
            "observation.state",
            fixed_f32(data.iter().map(|r| r.state.clone()), state_dim)?,
        ),
        (
            "action",
            fixed_f32(data.iter().map(|r| r.action.clone()), ACTION_NAMES.len())?,
        ),
        (
            "timestamp",
            Arc::new(Float32Array::from_iter_values(
                data.iter().map(|r| r.timestamp),
            )),
        ),
        (
            "frame_index",
            Arc::new(Int64Array::from_iter_values(
                data.iter().map(|r| r.frame_index),
            )),
        ),
        (
            "episode_index",
            Arc::new(Int64Array::from_iter_values(
                data.iter().map(|r| r.episode_index),
            )),
        ),
        (
            "index",
            Arc::new(Int64Array::from_iter_values(data.iter().map(|r| r.index))),
        ),
        (
            "task_index",
            Arc::new(Int64Array::from_iter_values(
                data.iter().map(|r| r.task_index),
            )),
        ),
    ];
    // The Hugging Face `datasets` features, as its own writer leaves them in the schema.
    let mut hf = serde_json::Map::new();
    for (name, feature) in info_features(meta) {
        if feature["dtype"] == "video" {
            continue;
        }
        let dtype = feature["dtype"].clone();
        let shape = feature["shape"][0].as_u64().unwrap_or(1);
        hf.insert(
            name,
            if shape == 1 {
                json!({"dtype": dtype, "_type": "Value"})
            } else {
                json!({"feature": {"dtype": dtype, "_type": "Value"}, "length": shape, "_type": "List"})
            },
        );
    }
    let metadata = HashMap::from([(
        "huggingface".to_owned(),
        json!({"info": {"features": hf}}).to_string(),
    )]);
    batch(columns, metadata)
}

fn batch(
    columns: Vec<(&str, ArrayRef)>,
    metadata: HashMap<String, String>,
) -> anyhow::Result<RecordBatch> {
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, array)| Field::new(*name, array.data_type().clone(), true))
        .collect();
    let schema = Arc::new(Schema::new(fields).with_metadata(metadata));
    Ok(RecordBatch::try_new(
        schema,
        columns.into_iter().map(|(_, a)| a).collect(),
    )?)
}

/// `task_index` and `task`, the task string being the pandas index (LeRobot reads
/// `tasks.iloc[task_index].name`): pandas finds that in the `pandas` schema metadata, which
/// pyarrow reads from the Arrow schema stored in the file.
fn tasks_batch(tasks: &[String]) -> anyhow::Result<RecordBatch> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{
            "name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object",
            "metadata": {"encoding": "UTF-8"}
        }],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "fiveshot", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.3.3"
    });
    batch(
        vec![
            (
                "task_index",
                Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            ),
            ("task", Arc::new(StringArray::from_iter_values(tasks))),
        ],
        HashMap::from([("pandas".to_owned(), pandas.to_string())]),
    )
}

fn int_column(values: impl Iterator<Item = i64>) -> ArrayRef {
    Arc::new(Int64Array::from_iter_values(values))
}

fn episodes_batch(data: &[DataRow], episodes: &[EpisodeRow]) -> anyhow::Result<RecordBatch> {
    let mut columns: Vec<(String, ArrayRef)> = Vec::new();
    columns.push((
        "episode_index".into(),
        int_column(episodes.iter().map(|e| e.episode_index)),
    ));
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        tasks.values().append_value(&e.task);
        tasks.append(true);
    }
    columns.push(("tasks".into(), Arc::new(tasks.finish())));
    columns.push((
        "length".into(),
        int_column(episodes.iter().map(|e| e.length)),
    ));
    columns.push((
        "data/chunk_index".into(),
        int_column(episodes.iter().map(|_| 0)),
    ));
    columns.push((
        "data/file_index".into(),
        int_column(episodes.iter().map(|_| 0)),
    ));
    columns.push((
        "dataset_from_index".into(),
        int_column(episodes.iter().map(|e| e.dataset_from_index)),
    ));
    columns.push((
        "dataset_to_index".into(),
        int_column(episodes.iter().map(|e| e.dataset_to_index)),
    ));
    for (c, camera) in CAMERAS.iter().enumerate() {
        let key = image_key(camera);
        columns.push((
            format!("videos/{key}/chunk_index"),
            int_column(episodes.iter().map(|_| 0)),
        ));
        columns.push((
            format!("videos/{key}/file_index"),
            int_column(episodes.iter().map(|_| 0)),
        ));
        columns.push((
            format!("videos/{key}/from_timestamp"),
            Arc::new(Float64Array::from_iter_values(
                episodes.iter().map(|e| e.video_from_timestamp[c]),
            )),
        ));
        columns.push((
            format!("videos/{key}/to_timestamp"),
            Arc::new(Float64Array::from_iter_values(
                episodes.iter().map(|e| e.video_to_timestamp[c]),
            )),
        ));
    }
    // Per-episode statistics of every feature, as `stats/<feature>/<stat>`.
    let per_episode: Vec<FeatureStats> = episodes
        .iter()
        .map(|e| {
            let rows = &data[e.dataset_from_index as usize..e.dataset_to_index as usize];
            FeatureStats::of(rows, std::slice::from_ref(e))
        })
        .collect();
    if let Some(first) = per_episode.first() {
        for (feature, stats) in &first.features {
            for stat in Stats::KEYS {
                let name = format!("stats/{feature}/{stat}");
                let column: ArrayRef = if stat == "count" {
                    let mut b = ListBuilder::new(Int64Builder::new());
                    for e in &per_episode {
                        b.values().append_value(e.features[feature].count as i64);
                        b.append(true);
                    }
                    Arc::new(b.finish())
                } else if stats.image {
                    // (3, 1, 1): list<list<list<double>>>.
                    let mut b =
                        ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                    for e in &per_episode {
                        for v in e.features[feature].values(stat) {
                            b.values().values().values().append_value(v);
                            b.values().values().append(true);
                            b.values().append(true);
                        }
                        b.append(true);
                    }
                    Arc::new(b.finish())
                } else {
                    let mut b = ListBuilder::new(Float64Builder::new());
                    for e in &per_episode {
                        b.values().append_slice(&e.features[feature].values(stat));
                        b.append(true);
                    }
                    Arc::new(b.finish())
                };
                columns.push((name, column));
            }
        }
    }
    columns.push((
        "meta/episodes/chunk_index".into(),
        int_column(episodes.iter().map(|_| 0)),
    ));
    columns.push((
        "meta/episodes/file_index".into(),
        int_column(episodes.iter().map(|_| 0)),
    ));
    let columns: Vec<(&str, ArrayRef)> = columns
        .iter()
        .map(|(n, a)| (n.as_str(), a.clone()))
        .collect();
    batch(columns, HashMap::new())
}

/// Every feature's statistics over a set of frames (and the episodes' pixel histograms).
#[derive(Debug)]
struct FeatureStats {
    features: BTreeMap<String, Stats>,
}

impl FeatureStats {
    fn of(data: &[DataRow], episodes: &[EpisodeRow]) -> Self {
        let mut features = BTreeMap::new();
        let state_dim = state_names().len();
        let vector = |f: &dyn Fn(&DataRow) -> Vec<f64>, dim: usize| {
            Stats::of_vectors(&data.iter().map(f).collect::<Vec<_>>(), dim)
        };
        features.insert(
            "observation.state".to_owned(),
            vector(
                &|r| r.state.iter().map(|v| f64::from(*v)).collect(),
                state_dim,
            ),
        );
        features.insert(
            "action".to_owned(),
            vector(
                &|r| r.action.iter().map(|v| f64::from(*v)).collect(),
                ACTION_NAMES.len(),
            ),
        );
        features.insert(
            "timestamp".to_owned(),
            vector(&|r| vec![f64::from(r.timestamp)], 1),
        );
        features.insert(
            "frame_index".to_owned(),
            vector(&|r| vec![r.frame_index as f64], 1),
        );
        features.insert(
            "episode_index".to_owned(),
            vector(&|r| vec![r.episode_index as f64], 1),
        );
        features.insert("index".to_owned(), vector(&|r| vec![r.index as f64], 1));
        features.insert(
            "task_index".to_owned(),
            vector(&|r| vec![r.task_index as f64], 1),
        );
        for (c, camera) in CAMERAS.iter().enumerate() {
            let mut total = ChannelHistogram::default();
            for e in episodes {
                if let Some(h) = e.image_histograms.get(c) {
                    total.add(h);
                }
            }
            features.insert(image_key(camera), Stats::of_histogram(&total));
        }
        Self { features }
    }

    fn dataset_json(&self) -> Value {
        Value::Object(
            self.features
                .iter()
                .map(|(name, s)| (name.clone(), s.to_json()))
                .collect(),
        )
    }
}

fn info_features(meta: &Meta<'_>) -> Vec<(String, Value)> {
    let mut features = vec![
        (
            "observation.state".to_owned(),
            json!({"dtype": "float32", "shape": [state_names().len()], "names": state_names()}),
        ),
        (
            "action".to_owned(),
            json!({"dtype": "float32", "shape": [ACTION_NAMES.len()], "names": ACTION_NAMES}),
        ),
    ];
    for camera in CAMERAS {
        let (w, h) = meta.image_sizes.get(camera).copied().unwrap_or_default();
        features.push((
            image_key(camera),
            json!({
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": meta.codec.name(),
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false,
                    "video.fps": meta.fps,
                    "video.channels": 3,
                    "has_audio": false,
                    "is_depth_map": false
                }
            }),
        ));
    }
    for (name, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        features.push((
            name.to_owned(),
            json!({"dtype": dtype, "shape": [1], "names": null}),
        ));
    }
    features
}

fn info_json(meta: &Meta<'_>, frames: usize, episodes: usize) -> Value {
    json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": meta.robot_type,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": meta.tasks.len(),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": meta.fps,
        "splits": {"train": format!("0:{episodes}")},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": Value::Object(info_features(meta).into_iter().collect()),
    })
}
