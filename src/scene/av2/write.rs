//! Writing a [`Scene`] as an AV2 scenario folder, in the form the official `av2` package reads
//! (`load_argoverse_scenario_parquet`, `ArgoverseStaticMap.from_json`).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use super::map::{write_log_map, LogMap};
use super::Av2Error;
use crate::scene::{AgentCategory, Scene, State, HISTORY_STEPS, TOTAL_STEPS};

/// Nanoseconds between steps (10 Hz).
const STEP_NS: f64 = 1e8;

/// The README's 16 columns, in order.
fn schema() -> Schema {
    let field = |name: &str, kind: DataType| Field::new(name, kind, true);
    Schema::new(vec![
        field("observed", DataType::Boolean),
        field("track_id", DataType::Utf8),
        field("object_type", DataType::Utf8),
        field("object_category", DataType::Int64),
        field("timestep", DataType::Int64),
        field("position_x", DataType::Float64),
        field("position_y", DataType::Float64),
        field("heading", DataType::Float64),
        field("velocity_x", DataType::Float64),
        field("velocity_y", DataType::Float64),
        field("scenario_id", DataType::Utf8),
        field("start_timestamp", DataType::Float64),
        field("end_timestamp", DataType::Float64),
        field("num_timestamps", DataType::Int64),
        field("focal_track_id", DataType::Utf8),
        field("city", DataType::Utf8),
    ])
}

/// The scenario id must be usable as a file name.
fn check_scenario_id(id: &str) -> Result<(), Av2Error> {
    let fine = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.');
    if id.is_empty() || id.starts_with('.') || !id.chars().all(fine) {
        return Err(Av2Error::unwritable(format!(
            "scenario id {id:?} is not a plain file name (letters, digits, '-', '_', '.')"
        )));
    }
    Ok(())
}

/// Writes `dir/scenario_<id>.parquet` and `dir/log_map_archive_<id>.json` (creating `dir`) and returns
/// their paths.
///
/// The parquet file has the README's 16 columns, one row per observed state, sorted by track id then
/// timestep as AV2's files are (so agents read back in id order). As in AV2's own files, test split
/// included, `num_timestamps` is 110 and `end_timestamp = start + 109·10⁸ ns` (av2 rebuilds the
/// timestamps as `linspace(start, end, num)`), and `observed` means "timestep < 50".
///
/// Fails when the scene has no observed state or not exactly one focal agent (AV2's `focal_track_id`),
/// or when its map cannot be expressed in AV2 ([`LogMap::from_map`]).
pub fn write_scenario(scene: &Scene, dir: &Path) -> Result<(PathBuf, PathBuf), Av2Error> {
    check_scenario_id(&scene.scenario_id)?;
    let focal: Vec<&str> = scene
        .agents
        .iter()
        .filter(|a| a.category == AgentCategory::Focal)
        .map(|a| a.id.as_str())
        .collect();
    let [focal] = focal[..] else {
        return Err(Av2Error::unwritable(format!(
            "AV2 needs exactly one focal agent, the scene has {}",
            focal.len()
        )));
    };
    let log_map = LogMap::from_map(&scene.map)?;
    let batch = tracks_batch(scene, focal)?;

    std::fs::create_dir_all(dir).map_err(|e| Av2Error::io(dir, e))?;
    let parquet = dir.join(format!("scenario_{}.parquet", scene.scenario_id));
    let map = dir.join(format!("log_map_archive_{}.json", scene.scenario_id));
    let parquet_error = |source| Av2Error::Parquet {
        path: parquet.clone(),
        source,
    };
    let file = File::create(&parquet).map_err(|e| Av2Error::io(&parquet, e))?;
    let properties = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut writer =
        ArrowWriter::try_new(file, batch.schema(), Some(properties)).map_err(parquet_error)?;
    writer.write(&batch).map_err(parquet_error)?;
    writer.close().map_err(parquet_error)?;
    write_log_map(&log_map, &map)?;
    Ok((parquet, map))
}

/// The rows of the parquet file.
fn tracks_batch(scene: &Scene, focal: &str) -> Result<RecordBatch, Av2Error> {
    let mut agents: Vec<_> = scene.agents.iter().collect();
    agents.sort_by(|a, b| a.id.cmp(&b.id));
    let mut observed = Vec::new();
    let mut track_id = Vec::new();
    let mut object_type = Vec::new();
    let mut category = Vec::new();
    let mut timestep = Vec::new();
    let mut columns: [Vec<f64>; 5] = Default::default();
    for agent in agents {
        let states = agent
            .history
            .iter()
            .chain(agent.future.iter().flatten())
            .enumerate()
            .filter(|(_, s)| s.observed);
        for (t, s) in states {
            let State {
                x,
                y,
                heading,
                vx,
                vy,
                ..
            } = *s;
            observed.push(t < HISTORY_STEPS);
            track_id.push(agent.id.as_str());
            object_type.push(agent.agent_type.as_str());
            category.push(agent.category.index() as i64);
            timestep.push(t as i64);
            for (column, value) in columns.iter_mut().zip([x, y, heading, vx, vy]) {
                column.push(value);
            }
        }
    }
    let rows = observed.len();
    if rows == 0 {
        return Err(Av2Error::unwritable("the scene has no observed state"));
    }
    let start = scene.start_timestamp_ns;
    let end = start + (TOTAL_STEPS - 1) as f64 * STEP_NS;
    let repeat = |s: &str| -> ArrayRef { Arc::new(StringArray::from(vec![s; rows])) };
    let [x, y, heading, vx, vy] = columns.map(|c| Arc::new(Float64Array::from(c)) as ArrayRef);
    let arrays: Vec<ArrayRef> = vec![
        Arc::new(BooleanArray::from(observed)),
        Arc::new(StringArray::from(track_id)),
        Arc::new(StringArray::from(object_type)),
        Arc::new(Int64Array::from(category)),
        Arc::new(Int64Array::from(timestep)),
        x,
        y,
        heading,
        vx,
        vy,
        repeat(&scene.scenario_id),
        Arc::new(Float64Array::from(vec![start; rows])),
        Arc::new(Float64Array::from(vec![end; rows])),
        Arc::new(Int64Array::from(vec![TOTAL_STEPS as i64; rows])),
        repeat(focal),
        repeat(&scene.city),
    ];
    RecordBatch::try_new(Arc::new(schema()), arrays).map_err(|e| {
        // Only reachable if the schema and the arrays above disagree.
        Av2Error::unwritable(format!("building the parquet rows: {e}"))
    })
}
