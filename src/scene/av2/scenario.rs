//! Reading `scenario_<id>.parquet` (one row per observed (track, timestep)) and a scenario folder into a
//! [`Scene`].

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use super::columns::{bad_value, Columns, Strings};
use super::map::read_log_map;
use super::Av2Error;
use crate::scene::{Agent, AgentCategory, AgentType, Scene, State, HISTORY_STEPS, TOTAL_STEPS};

/// The columns the reader uses; any others (`observed`, `end_timestamp`, `num_timestamps`, and extras
/// such as `map_id` or `slice_id`) are not read. `observed` in AV2 means "inside the 5 s history", which
/// the timestep already says; a state is observed when its row exists.
const COLUMNS: [&str; 13] = [
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "focal_track_id",
    "city",
];

/// One track of the file: every row of one `track_id`.
#[derive(Clone, Debug, PartialEq)]
pub struct Track {
    pub id: String,
    pub agent_type: AgentType,
    pub category: AgentCategory,
    /// [`TOTAL_STEPS`] states, index = timestep; `observed` is true where the file has a row.
    pub states: Vec<State>,
}

impl Track {
    /// Whether the track has a row in the history (timesteps 0..50), i.e. whether it is an agent.
    pub fn in_history(&self) -> bool {
        self.states[..HISTORY_STEPS].iter().any(|s| s.observed)
    }
}

/// The content of a scenario parquet file: its scenario-level columns and all its tracks, including
/// those seen only in the future (which do not become agents).
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioTracks {
    pub scenario_id: String,
    pub city: String,
    pub start_timestamp_ns: f64,
    pub focal_track_id: String,
    /// Tracks in order of first appearance in the file.
    pub tracks: Vec<Track>,
    /// Whether any row has a timestep ≥ 50 (train/val); false on the test split.
    pub has_future: bool,
    /// For each track, the file row of its first history state (ordering agents as QCNet does).
    first_history_row: Vec<Option<usize>>,
}

impl ScenarioTracks {
    /// The agents (QCNet's rule): every track observed at least once in the history, in order of its
    /// first history row (for AV2's files, sorted by track, that is file order). Agents get 60 future
    /// states when the file has a future, `None` otherwise.
    pub fn into_agents(self) -> Vec<Agent> {
        let mut order: Vec<(usize, Track)> = self
            .first_history_row
            .into_iter()
            .zip(self.tracks)
            .filter_map(|(row, track)| row.map(|r| (r, track)))
            .collect();
        order.sort_by_key(|(row, _)| *row);
        let has_future = self.has_future;
        order
            .into_iter()
            .map(|(_, mut track)| {
                let future = track.states.split_off(HISTORY_STEPS);
                Agent {
                    id: track.id,
                    agent_type: track.agent_type,
                    category: track.category,
                    history: track.states,
                    future: has_future.then_some(future),
                }
            })
            .collect()
    }
}

/// The scenario-level columns, taken from the first row and required to be the same in every row.
struct Constants {
    scenario_id: String,
    city: String,
    focal_track_id: String,
    start_timestamp_ns: f64,
}

/// Reads a scenario parquet file. Columns may come in any order and any integer/float width.
pub fn read_tracks(path: &Path) -> Result<ScenarioTracks, Av2Error> {
    // The parquet crate panics on some corrupt files (a dictionary page missing, found by
    // tests/fuzz.rs) instead of returning an error: a corrupt file is refused, naming it, either way.
    // Everything the read touches is its own, so nothing is left half-changed by the unwinding.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_tracks_unguarded(path)))
        .unwrap_or_else(|panic| {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("unknown failure");
            Err(Av2Error::content(
                path,
                format!("not a readable parquet file: the decoder failed ({why})"),
            ))
        })
}

fn read_tracks_unguarded(path: &Path) -> Result<ScenarioTracks, Av2Error> {
    let parquet_error = |source| Av2Error::Parquet {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(|e| Av2Error::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_error)?;
    let fields = builder.schema().fields();
    let mut roots = Vec::with_capacity(COLUMNS.len());
    for column in COLUMNS {
        let index = fields
            .iter()
            .position(|f| f.name() == column)
            .ok_or_else(|| Av2Error::MissingColumn {
                path: path.to_path_buf(),
                column,
            })?;
        roots.push(index);
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder
        .with_projection(mask)
        .with_batch_size(1 << 16)
        .build()
        .map_err(parquet_error)?;

    let mut reading = Reading {
        path,
        constants: None,
        tracks: Vec::new(),
        rows: Vec::new(),
        index: HashMap::new(),
        has_future: false,
    };
    let mut first_row = 0;
    for batch in reader {
        let batch = batch.map_err(|source| Av2Error::Arrow {
            path: path.to_path_buf(),
            source,
        })?;
        reading.batch(&Columns {
            path,
            batch: &batch,
            first_row,
        })?;
        first_row += batch.num_rows();
    }
    let Some(constants) = reading.constants else {
        return Err(Av2Error::content(path, "has no rows"));
    };
    let first_history_row = reading
        .rows
        .iter()
        .map(|rows| rows[..HISTORY_STEPS].iter().flatten().min().copied())
        .collect();
    Ok(ScenarioTracks {
        scenario_id: constants.scenario_id,
        city: constants.city,
        start_timestamp_ns: constants.start_timestamp_ns,
        focal_track_id: constants.focal_track_id,
        tracks: reading.tracks,
        has_future: reading.has_future,
        first_history_row,
    })
}

/// The state of a read in progress.
struct Reading<'p> {
    path: &'p Path,
    constants: Option<Constants>,
    tracks: Vec<Track>,
    /// Per track and timestep, the file row that set the state (for duplicate errors and ordering).
    rows: Vec<Vec<Option<usize>>>,
    index: HashMap<String, usize>,
    has_future: bool,
}

impl Reading<'_> {
    fn batch<'a>(&mut self, c: &Columns<'a>) -> Result<(), Av2Error> {
        let path = self.path;
        let track_id = c.strings("track_id")?;
        let object_type = c.strings("object_type")?;
        let category = c.ints("object_category")?;
        let timestep = c.ints("timestep")?;
        let x = c.floats("position_x")?;
        let y = c.floats("position_y")?;
        let heading = c.floats("heading")?;
        let vx = c.floats("velocity_x")?;
        let vy = c.floats("velocity_y")?;
        let scenario_id = c.strings("scenario_id")?;
        let city = c.strings("city")?;
        let focal = c.strings("focal_track_id")?;
        let start = c.floats("start_timestamp")?;

        let mut last: Option<(&str, usize)> = None;
        for i in 0..c.batch.num_rows() {
            let row = c.first_row + i;
            let text = |column: &'static str, s: &Strings<'a>| -> Result<&'a str, Av2Error> {
                s.get(i)
                    .map_err(|problem| bad_value(path, row, column, problem))
            };
            let constants = [
                ("scenario_id", text("scenario_id", &scenario_id)?),
                ("city", text("city", &city)?),
                ("focal_track_id", text("focal_track_id", &focal)?),
            ];
            match &self.constants {
                None => {
                    self.constants = Some(Constants {
                        scenario_id: constants[0].1.to_string(),
                        city: constants[1].1.to_string(),
                        focal_track_id: constants[2].1.to_string(),
                        start_timestamp_ns: start[i],
                    })
                }
                Some(first) => {
                    let expected = [&first.scenario_id, &first.city, &first.focal_track_id];
                    for ((column, value), want) in constants.iter().zip(expected) {
                        if value != want {
                            let problem = format!("{value:?} differs from row 0's {want:?}");
                            return Err(bad_value(path, row, column, problem));
                        }
                    }
                    if start[i].to_bits() != first.start_timestamp_ns.to_bits() {
                        let problem = format!(
                            "{} differs from row 0's {}",
                            start[i], first.start_timestamp_ns
                        );
                        return Err(bad_value(path, row, "start_timestamp", problem));
                    }
                }
            }

            let id = text("track_id", &track_id)?;
            let kind = text("object_type", &object_type)?;
            let t = usize::try_from(timestep[i])
                .ok()
                .filter(|&t| t < TOTAL_STEPS)
                .ok_or_else(|| {
                    let problem = format!(
                        "timestep {} is outside 0..={}",
                        timestep[i],
                        TOTAL_STEPS - 1
                    );
                    bad_value(path, row, "timestep", problem)
                })?;
            let k = match last {
                Some((previous, k)) if previous == id => k,
                _ => self.track(id, kind, category[i], row)?,
            };
            last = Some((id, k));
            let track = &self.tracks[k];
            if track.agent_type.as_str() != kind {
                let problem = format!(
                    "track {id:?} changes object_type from {} to {kind:?}",
                    track.agent_type
                );
                return Err(bad_value(path, row, "object_type", problem));
            }
            if track.category.index() as i64 != category[i] {
                let problem = format!(
                    "track {id:?} changes object_category from {} to {}",
                    track.category.index(),
                    category[i]
                );
                return Err(bad_value(path, row, "object_category", problem));
            }
            if let Some(first_row) = self.rows[k][t] {
                return Err(Av2Error::DuplicateState {
                    path: path.to_path_buf(),
                    track: id.to_string(),
                    timestep: t,
                    first_row,
                    row,
                });
            }
            self.rows[k][t] = Some(row);
            self.tracks[k].states[t] = State {
                x: x[i],
                y: y[i],
                heading: heading[i],
                vx: vx[i],
                vy: vy[i],
                observed: true,
            };
            self.has_future |= t >= HISTORY_STEPS;
        }
        Ok(())
    }

    /// The index of track `id`, creating it (from this row's type and category) on first sight.
    fn track(
        &mut self,
        id: &str,
        kind: &str,
        category: i64,
        row: usize,
    ) -> Result<usize, Av2Error> {
        if let Some(&k) = self.index.get(id) {
            return Ok(k);
        }
        let agent_type = AgentType::parse(kind).ok_or_else(|| {
            bad_value(
                self.path,
                row,
                "object_type",
                format!("unknown object_type {kind:?}"),
            )
        })?;
        let category = AgentCategory::from_code(category).ok_or_else(|| {
            let problem = format!("unknown object_category {category} (expected 0 to 3)");
            bad_value(self.path, row, "object_category", problem)
        })?;
        let k = self.tracks.len();
        self.tracks.push(Track {
            id: id.to_string(),
            agent_type,
            category,
            states: vec![State::default(); TOTAL_STEPS],
        });
        self.rows.push(vec![None; TOTAL_STEPS]);
        self.index.insert(id.to_string(), k);
        Ok(k)
    }
}

/// Reads a scenario from its two files. The scene is not validated (see the module docs).
pub fn read_scenario(parquet: &Path, map: &Path) -> Result<Scene, Av2Error> {
    let tracks = read_tracks(parquet)?;
    let map = read_log_map(map)?.to_map();
    Ok(Scene {
        scenario_id: tracks.scenario_id.clone(),
        city: tracks.city.clone(),
        start_timestamp_ns: tracks.start_timestamp_ns,
        agents: tracks.into_agents(),
        map,
    })
}

/// The `scenario_<id>.parquet` and `log_map_archive_<id>.json` of a scenario folder. When several files
/// match, the ones named after the folder win.
pub fn scenario_files(dir: &Path) -> Result<(PathBuf, PathBuf), Av2Error> {
    let entries = std::fs::read_dir(dir).map_err(|e| Av2Error::io(dir, e))?;
    let mut parquets = Vec::new();
    let mut maps = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Av2Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("scenario_") && name.ends_with(".parquet") {
            parquets.push(name);
        } else if name.starts_with("log_map_archive_") && name.ends_with(".json") {
            maps.push(name);
        }
    }
    let folder = dir.file_name().map(|n| n.to_string_lossy().into_owned());
    let pick = |mut names: Vec<String>, pattern: &str, own: Option<String>| {
        names.sort();
        match names.len() {
            0 => Err(Av2Error::content(
                dir,
                format!("no {pattern} in this folder"),
            )),
            1 => Ok(dir.join(&names[0])),
            _ => match own.filter(|own| names.contains(own)) {
                Some(own) => Ok(dir.join(own)),
                None => Err(Av2Error::content(
                    dir,
                    format!(
                        "{} files match {pattern}: {}",
                        names.len(),
                        names.join(", ")
                    ),
                )),
            },
        }
    };
    let parquet = pick(
        parquets,
        "scenario_<id>.parquet",
        folder.as_ref().map(|f| format!("scenario_{f}.parquet")),
    )?;
    let map = pick(
        maps,
        "log_map_archive_<id>.json",
        folder.map(|f| format!("log_map_archive_{f}.json")),
    )?;
    Ok((parquet, map))
}

/// Reads the scenario in folder `dir` (AV2 layout: `<split>/<id>/scenario_<id>.parquet` and
/// `<split>/<id>/log_map_archive_<id>.json`).
pub fn read_scenario_dir(dir: &Path) -> Result<Scene, Av2Error> {
    let (parquet, map) = scenario_files(dir)?;
    read_scenario(&parquet, &map)
}
