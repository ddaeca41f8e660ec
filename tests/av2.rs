//! The AV2 reader and writer on the real samples in `tests/data/av2/` (see its README for where they
//! come from, their licence, and the counts asserted here).

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::types::Int32Type;
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, DictionaryArray, Float32Array, Float64Array,
    Int32Array, Int64Array, LargeStringArray, RecordBatch, StringArray, StringViewArray,
    UInt8Array,
};
use lanet::scene::av2::{
    read_log_map, read_scenario, read_scenario_dir, read_tracks, scenario_files, write_scenario,
    Av2Error, Dataset, LogMap,
};
use lanet::scene::{
    Agent, AgentCategory, AgentType, ElementClass, ElementKind, Limits, Map, Scene, State,
    CURRENT_STEP, HISTORY_STEPS,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/av2")
}

fn dataset() -> Dataset {
    Dataset::open(&data(), "scenarios").unwrap()
}

/// The README's table: scenario id → (city, timesteps in the file, tracks in the file).
const README_SCENARIOS: [(&str, &str, usize, usize); 7] = [
    ("000f20cc-2507-4d6e-9490-73cf07e66eb3", "miami", 50, 32),
    (
        "00a0ec58-1fb9-4a2b-bfd7-f4e5da7a9eff",
        "washington-dc",
        110,
        73,
    ),
    ("01844147-17ff-4335-8186-c10c2b989260", "miami", 110, 37),
    (
        "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca",
        "pittsburgh",
        110,
        40,
    ),
    ("0a0af725-fbc3-41de-b969-3be718f694e2", "austin", 50, 19),
    ("0a1e6f0a-1817-4a98-b02e-db8c9327d151", "austin", 110, 58),
    (
        "fff0dc7c-2001-4393-a24e-bdbc4eab4fb0",
        "pittsburgh",
        110,
        141,
    ),
];

/// Every map archive of the samples: the 7 scenario maps, then the 5 stand-alone ones.
fn all_maps() -> Vec<PathBuf> {
    let mut maps: Vec<PathBuf> = dataset()
        .dirs()
        .iter()
        .map(|d| scenario_files(d).unwrap().1)
        .collect();
    let mut standalone: Vec<PathBuf> = std::fs::read_dir(data().join("maps"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    standalone.sort();
    maps.extend(standalone);
    maps
}

fn validated(mut scene: Scene) -> Scene {
    scene.validate(&Limits::default()).unwrap();
    scene
}

#[test]
fn the_licence_notice_travels_with_the_samples() {
    let readme = std::fs::read_to_string(data().join("README.md")).unwrap();
    assert!(readme.contains("CC BY-NC-SA 4.0 by Argo AI"));
}

#[test]
fn every_scenario_reads_and_validates_with_the_readme_counts() {
    let dataset = dataset();
    assert_eq!(dataset.len(), README_SCENARIOS.len());
    for (dir, (id, city, steps, tracks)) in dataset.dirs().iter().zip(README_SCENARIOS) {
        assert!(dir.ends_with(id), "{dir:?}");
        let (parquet, _) = scenario_files(dir).unwrap();
        let file = read_tracks(&parquet).unwrap();
        assert_eq!(file.scenario_id, id);
        assert_eq!(file.city, city);
        assert_eq!(file.tracks.len(), tracks, "{id}: tracks in the file");
        assert_eq!(file.has_future, steps == 110, "{id}");
        let last_step = file
            .tracks
            .iter()
            .flat_map(|t| t.states.iter().enumerate().filter(|(_, s)| s.observed))
            .map(|(t, _)| t)
            .max()
            .unwrap();
        assert_eq!(last_step + 1, steps, "{id}: timesteps in the file");

        let scene = validated(read_scenario_dir(dir).unwrap());
        assert_eq!(
            (scene.scenario_id.as_str(), scene.city.as_str()),
            (id, city)
        );
        assert_eq!(scene.start_timestamp_ns, file.start_timestamp_ns);
        assert!(scene.start_timestamp_ns > 1e17, "{id}: nanoseconds");
        let focal = scene.focal().expect("a focal agent");
        assert_eq!(focal.id, file.focal_track_id);
        assert!(
            focal.current().is_some(),
            "{id}: the focal agent is observed now"
        );
        assert!(
            scene.agents.iter().any(|a| a.id == "AV"),
            "{id}: the ego track"
        );
        // Agents are the tracks seen in the history, in file order; none is lost or invented.
        let in_history: Vec<&str> = file
            .tracks
            .iter()
            .filter(|t| t.in_history())
            .map(|t| t.id.as_str())
            .collect();
        let agents: Vec<&str> = scene.agents.iter().map(|a| a.id.as_str()).collect();
        assert_eq!(agents, in_history, "{id}");
        assert!(scene.agents.len() <= tracks);
        for a in &scene.agents {
            assert!(a.observed_history() > 0);
            assert_eq!(a.future.is_some(), steps == 110);
        }
        assert_eq!(scene.has_future(), steps == 110);
    }
}

#[test]
fn the_readme_totals_count_every_track_in_the_files_not_only_the_agents() {
    let mut by_type: BTreeMap<&str, usize> = BTreeMap::new();
    let mut by_category: BTreeMap<&str, usize> = BTreeMap::new();
    let mut agents = 0;
    let mut tracks = 0;
    for dir in dataset().dirs() {
        let file = read_tracks(&scenario_files(dir).unwrap().0).unwrap();
        for t in &file.tracks {
            *by_type.entry(t.agent_type.as_str()).or_default() += 1;
            *by_category.entry(t.category.as_str()).or_default() += 1;
        }
        tracks += file.tracks.len();
        agents += file.into_agents().len();
    }
    let want_types = BTreeMap::from([
        ("vehicle", 255),
        ("pedestrian", 71),
        ("static", 34),
        ("background", 20),
        ("riderless_bicycle", 11),
        ("cyclist", 4),
        ("construction", 2),
        ("unknown", 2),
        ("motorcyclist", 1),
    ]);
    let want_categories = BTreeMap::from([
        ("fragment", 337),
        ("unscored", 40),
        ("scored", 16),
        ("focal", 7),
    ]);
    assert_eq!(by_type, want_types);
    assert_eq!(by_category, want_categories);
    assert_eq!(tracks, 400);
    // 102 tracks appear only in the future and are not agents (QCNet's rule).
    assert_eq!(agents, 298);
}

#[test]
fn the_av2_api_sample_matches_the_qcnet_preprocessing_counts() {
    // MODEL.md §1: A = 38 agents (25 observed at step 49), 71 lanes, 6 crosswalks.
    let dir = data().join("scenarios/0a1e6f0a-1817-4a98-b02e-db8c9327d151");
    let scene = validated(read_scenario_dir(&dir).unwrap());
    assert_eq!(scene.agents.len(), 38);
    let current = scene
        .agents
        .iter()
        .filter(|a| a.current().is_some())
        .count();
    assert_eq!(current, 25);
    assert_eq!(scene.map.count(ElementClass::LaneCenterline), 71);
    assert_eq!(scene.map.count(ElementClass::Crosswalk), 6);
    // This file (fastparquet, extra columns map_id and slice_id) reads like the others.
    let focal = scene.focal().unwrap();
    assert_eq!(focal.id, "138951");
    assert_eq!(focal.category, AgentCategory::Focal);
    assert_eq!(focal.agent_type, AgentType::Vehicle);
}

/// Road-edge pieces in element order, grouped by area.
fn road_edge_rings(map: &Map) -> BTreeMap<u64, Vec<&[lanet::scene::Point]>> {
    let mut rings: BTreeMap<u64, Vec<&[lanet::scene::Point]>> = BTreeMap::new();
    for e in &map.elements {
        if let ElementKind::RoadEdge { area_id } = e.kind {
            rings.entry(area_id).or_default().push(&e.points);
        }
    }
    rings
}

#[test]
fn every_map_converts_with_plausible_counts() {
    let maps = all_maps();
    assert_eq!(maps.len(), 12);
    let mut derived = 0;
    for path in &maps {
        let name = path.file_name().unwrap().to_string_lossy();
        let archive = read_log_map(path).unwrap();
        let lanes = archive.lane_segments.len();
        let map = archive.to_map();
        assert_eq!(map.count(ElementClass::LaneCenterline), lanes, "{name}");
        assert_eq!(
            map.count(ElementClass::Crosswalk),
            archive.pedestrian_crossings.len(),
            "{name}"
        );
        let boundaries = map.count(ElementClass::LaneBoundary);
        if lanes >= 17 {
            // Real maps: neighbouring lanes share boundaries, so de-duplication must bite.
            assert!(
                boundaries < 2 * lanes,
                "{name}: {boundaries} boundaries, {lanes} lanes"
            );
            assert!(boundaries > lanes / 2, "{name}");
        }
        let rings = road_edge_rings(&map);
        assert_eq!(rings.len(), archive.drivable_areas.len(), "{name}");
        for (area, pieces) in &rings {
            let ring = &archive.drivable_areas[&area.to_string()].area_boundary;
            assert_eq!(
                pieces[0][0], ring[0],
                "{name}: area {area} starts at its ring's start"
            );
            for w in pieces.windows(2) {
                assert_eq!(
                    w[0].last(),
                    w[1].first(),
                    "{name}: area {area} is contiguous"
                );
            }
            assert_eq!(
                pieces.last().unwrap().last(),
                Some(&ring[0]),
                "{name}: closed"
            );
            for piece in pieces {
                let length: f64 = piece
                    .windows(2)
                    .map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y))
                    .sum();
                assert!(length <= 20.0 + 1e-6, "{name}: a {length} m piece");
            }
        }
        for lane in archive.lane_segments.values() {
            let element = map.element(lane.id).unwrap();
            match &lane.centerline {
                Some(c) => assert_eq!(&element.points, c),
                None => {
                    derived += 1;
                    assert_eq!(element.points.len(), 10, "{name}: lane {}", lane.id);
                    // The derived centerline lies between its boundaries: its ends are the midpoints
                    // of the boundaries' ends.
                    let (l, r) = (&lane.left_lane_boundary, &lane.right_lane_boundary);
                    let mid = |a: &lanet::scene::Point, b: &lanet::scene::Point| {
                        ((a.x + b.x) / 2.0, (a.y + b.y) / 2.0)
                    };
                    let (first, last) = (element.points[0], element.points[9]);
                    let want_first = mid(&l[0], &r[0]);
                    let want_last = mid(l.last().unwrap(), r.last().unwrap());
                    assert!((first.x - want_first.0).abs() + (first.y - want_first.1).abs() < 1e-9);
                    assert!((last.x - want_last.0).abs() + (last.y - want_last.1).abs() < 1e-9);
                }
            }
        }
        eprintln!(
            "{name}: {lanes} lanes → {boundaries} boundaries, {} road edges, {} crosswalks, {} points",
            rings.values().map(Vec::len).sum::<usize>(),
            map.count(ElementClass::Crosswalk),
            map.num_points()
        );
        // The map alone passes validation (with one stand-in agent).
        let mut scene = Scene {
            scenario_id: "map".into(),
            city: "test".into(),
            start_timestamp_ns: 0.0,
            agents: vec![Agent {
                id: "a".into(),
                agent_type: AgentType::Vehicle,
                category: AgentCategory::Focal,
                history: vec![State::default(); HISTORY_STEPS],
                future: None,
            }],
            map,
        };
        let report = scene.validate(&Limits::default()).unwrap();
        assert!(
            report.dropped_relations > 0,
            "{name}: AV2 maps reference outside lanes"
        );
    }
    // The four sensor-log maps and the dummy map have no centerlines: 150+211+183+199+3 lanes.
    assert_eq!(derived, 746);
}

#[test]
fn map_round_trips_are_lossless() {
    for path in all_maps() {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let archive = read_log_map(&path).unwrap();
        let map = archive.to_map();
        let back = LogMap::from_map(&map).unwrap();
        if archive
            .lane_segments
            .values()
            .all(|l| l.centerline.is_some())
        {
            assert_eq!(back, archive, "{name}");
        } else {
            // Sensor-log maps come back with the derived centerlines added, and nothing else changed.
            let mut without = back.clone();
            for lane in without.lane_segments.values_mut() {
                lane.centerline = None;
            }
            assert_eq!(without, archive, "{name}");
        }
        assert_eq!(back.to_map(), map, "{name}");
        // Element ids survive validation dropping the dangling relations (see the id scheme).
        let mut pruned = map.clone();
        pruned.relations.retain(|r| map.element(r.from).is_some());
        assert!(pruned.relations.len() < map.relations.len(), "{name}");
        assert_eq!(
            LogMap::from_map(&pruned).unwrap().to_map(),
            pruned,
            "{name}"
        );
    }
}

#[test]
fn scenario_round_trips_are_lossless() {
    let out = tempfile::tempdir().unwrap();
    for dir in dataset().dirs() {
        let scene = read_scenario_dir(dir).unwrap();
        // As read (dangling relations kept) …
        let written = out.path().join("raw").join(&scene.scenario_id);
        write_scenario(&scene, &written).unwrap();
        let back = read_scenario_dir(&written).unwrap();
        assert_eq!(back, scene, "{dir:?}");
        // … and as validated, the way a pipeline would write it.
        let scene = validated(scene);
        let written = out.path().join("validated").join(&scene.scenario_id);
        let (parquet, map) = write_scenario(&scene, &written).unwrap();
        let id = &scene.scenario_id;
        assert_eq!(parquet, written.join(format!("scenario_{id}.parquet")));
        assert_eq!(map, written.join(format!("log_map_archive_{id}.json")));
        assert_eq!(
            validated(read_scenario(&parquet, &map).unwrap()),
            scene,
            "{dir:?}"
        );
    }
}

/// Every cell of a parquet file as text, by column name, in file order.
fn cells(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(path).unwrap())
        .unwrap()
        .build()
        .unwrap();
    let mut names = Vec::new();
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.unwrap();
        names = batch
            .schema()
            .fields()
            .iter()
            .map(|f| format!("{} {}", f.name(), f.data_type()))
            .collect();
        for i in 0..batch.num_rows() {
            let row = batch
                .columns()
                .iter()
                .map(|c| {
                    let any = c.as_any();
                    if let Some(a) = any.downcast_ref::<StringArray>() {
                        a.value(i).to_string()
                    } else if let Some(a) = any.downcast_ref::<Int64Array>() {
                        a.value(i).to_string()
                    } else if let Some(a) = any.downcast_ref::<Float64Array>() {
                        format!("{:?}", a.value(i))
                    } else if let Some(a) = any.downcast_ref::<BooleanArray>() {
                        a.value(i).to_string()
                    } else {
                        format!("<{}>", c.data_type())
                    }
                })
                .collect();
            rows.push(row);
        }
    }
    (names, rows)
}

#[test]
fn written_parquet_equals_the_source_file_restricted_to_the_agents() {
    let out = tempfile::tempdir().unwrap();
    for dir in dataset().dirs() {
        let (source, _) = scenario_files(dir).unwrap();
        let scene = read_scenario_dir(dir).unwrap();
        let agents: HashSet<&str> = scene.agents.iter().map(|a| a.id.as_str()).collect();
        let (written, _) = write_scenario(&scene, &out.path().join(&scene.scenario_id)).unwrap();
        let (names, rows) = cells(&written);
        let (source_names, source_rows) = cells(&source);
        // The README's 16 columns, names, types and order (the av2-api sample has 2 extra ones).
        assert_eq!(names[..], source_names[..16], "{dir:?}");
        assert_eq!(names.len(), 16);
        let kept: Vec<Vec<String>> = source_rows
            .into_iter()
            .filter(|r| agents.contains(r[1].as_str()))
            .map(|mut r| {
                r.truncate(16);
                r
            })
            .collect();
        // Same rows, same order, same values: timestamps, num_timestamps and `observed` included.
        assert_eq!(rows, kept, "{dir:?}");
    }
}

/// Writes a one-track parquet file with the given columns, for the error tests.
fn write_parquet(path: &Path, columns: Vec<(&str, ArrayRef)>) {
    let batch = RecordBatch::try_from_iter(columns).unwrap();
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(path).unwrap(), batch.schema(), None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

/// Columns of a valid two-row file: track "7" at timesteps 49 and `t2`.
fn columns(t2: i64) -> Vec<(&'static str, ArrayRef)> {
    let s = |v: &str| Arc::new(StringArray::from(vec![v, v])) as ArrayRef;
    let f = |a: f64, b: f64| Arc::new(Float64Array::from(vec![a, b])) as ArrayRef;
    vec![
        ("track_id", s("7")),
        ("object_type", s("cyclist")),
        ("object_category", Arc::new(Int64Array::from(vec![3, 3]))),
        ("timestep", Arc::new(Int64Array::from(vec![49, t2]))),
        ("position_x", f(1.0, 2.0)),
        ("position_y", f(3.0, 4.0)),
        ("heading", f(0.5, 0.5)),
        ("velocity_x", f(1.0, 1.0)),
        ("velocity_y", f(0.0, 0.0)),
        ("scenario_id", s("x")),
        ("start_timestamp", f(1e17, 1e17)),
        ("focal_track_id", s("7")),
        ("city", s("austin")),
    ]
}

fn replaced(name: &str, array: ArrayRef) -> Vec<(&'static str, ArrayRef)> {
    columns(60)
        .into_iter()
        .map(|(n, a)| {
            if n == name {
                (n, array.clone())
            } else {
                (n, a)
            }
        })
        .collect()
}

fn error_of(dir: &Path, columns: Vec<(&str, ArrayRef)>) -> String {
    let path = dir.join("bad.parquet");
    write_parquet(&path, columns);
    let e = read_tracks(&path).unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("bad.parquet"),
        "error must name the file: {text}"
    );
    text
}

#[test]
fn other_integer_float_and_string_encodings_read_like_the_usual_ones() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("narrow.parquet");
    let mut cols = replaced("timestep", Arc::new(Int32Array::from(vec![49, 60])));
    for (name, array) in cols.iter_mut() {
        match *name {
            "object_category" => *array = Arc::new(UInt8Array::from(vec![3, 3])),
            "position_x" => *array = Arc::new(Float32Array::from(vec![1.0, 2.0])),
            "velocity_y" => *array = Arc::new(Int64Array::from(vec![0, 0])),
            "track_id" => *array = Arc::new(DictionaryArray::<Int32Type>::from_iter(["7", "7"])),
            "object_type" => *array = Arc::new(BinaryArray::from_vec(vec![b"cyclist", b"cyclist"])),
            "city" => *array = Arc::new(LargeStringArray::from(vec!["austin", "austin"])),
            "scenario_id" => *array = Arc::new(StringViewArray::from(vec!["x", "x"])),
            _ => {}
        }
    }
    cols.push(("map_id", Arc::new(Int32Array::from(vec![1, 1]))));
    write_parquet(&path, cols);
    // The encodings survive in the file (parquet keeps the arrow schema), so the reader meets them.
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap()).unwrap();
    let types: Vec<String> = ["track_id", "object_type", "city", "scenario_id", "timestep"]
        .iter()
        .map(|c| {
            builder
                .schema()
                .field_with_name(c)
                .unwrap()
                .data_type()
                .to_string()
        })
        .collect();
    assert_eq!(
        types,
        [
            "Dictionary(Int32, Utf8)",
            "Binary",
            "LargeUtf8",
            "Utf8View",
            "Int32"
        ]
    );
    let file = read_tracks(&path).unwrap();
    assert_eq!(
        (file.scenario_id.as_str(), file.city.as_str()),
        ("x", "austin")
    );
    assert!(file.has_future);
    let agents = file.into_agents();
    assert_eq!(agents.len(), 1);
    let a = &agents[0];
    assert_eq!(
        (a.id.as_str(), a.category, a.agent_type),
        ("7", AgentCategory::Focal, AgentType::Cyclist)
    );
    assert_eq!(a.history[CURRENT_STEP].x, 1.0);
    assert!(a.history[CURRENT_STEP].observed && !a.history[0].observed);
    let future = a.future.as_ref().unwrap();
    assert_eq!(future[10].x, 2.0);
    assert_eq!(future.iter().filter(|s| s.observed).count(), 1);
}

#[test]
fn bad_files_are_refused_with_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();

    let missing: Vec<_> = columns(60)
        .into_iter()
        .filter(|(n, _)| *n != "heading")
        .collect();
    assert!(error_of(d, missing).contains("missing column `heading`"));

    let e = error_of(
        d,
        replaced("timestep", Arc::new(StringArray::from(vec!["a", "b"]))),
    );
    assert!(
        e.contains("column `timestep` has type Utf8, expected an integer"),
        "{e}"
    );

    let e = error_of(d, columns(110));
    assert!(
        e.contains("row 1, column `timestep`: timestep 110 is outside 0..=109"),
        "{e}"
    );

    let e = error_of(d, columns(49));
    assert!(
        e.contains("track \"7\" has two rows for timestep 49 (rows 0 and 1)"),
        "{e}"
    );

    let e = error_of(
        d,
        replaced(
            "object_type",
            Arc::new(StringArray::from(vec!["car", "car"])),
        ),
    );
    assert!(
        e.contains("row 0, column `object_type`: unknown object_type \"car\""),
        "{e}"
    );

    let e = error_of(
        d,
        replaced("object_category", Arc::new(Int64Array::from(vec![3, 4]))),
    );
    assert!(
        e.contains(
            "row 1, column `object_category`: track \"7\" changes object_category from 3 to 4"
        ),
        "{e}"
    );

    let e = error_of(
        d,
        replaced("object_category", Arc::new(Int64Array::from(vec![9, 9]))),
    );
    assert!(e.contains("unknown object_category 9"), "{e}");

    let e = error_of(
        d,
        replaced("city", Arc::new(StringArray::from(vec!["austin", "miami"]))),
    );
    assert!(
        e.contains("row 1, column `city`: \"miami\" differs from row 0's \"austin\""),
        "{e}"
    );

    let e = error_of(
        d,
        replaced(
            "position_x",
            Arc::new(Float64Array::from(vec![Some(1.0), None])),
        ),
    );
    assert!(e.contains("row 1, column `position_x`: is null"), "{e}");

    let e = error_of(
        d,
        replaced("timestep", Arc::new(Float64Array::from(vec![49.0, 60.5]))),
    );
    assert!(e.contains("60.5 is not a whole number"), "{e}");

    let no_rows: Vec<_> = columns(60)
        .into_iter()
        .map(|(n, a)| (n, a.slice(0, 0)))
        .collect();
    assert!(error_of(d, no_rows).contains("has no rows"));

    std::fs::write(d.join("bad.parquet"), b"not parquet").unwrap();
    let e = read_tracks(&d.join("bad.parquet")).unwrap_err();
    assert!(matches!(e, Av2Error::Parquet { .. }), "{e}");

    // Maps: a key that is not its element's id, and broken JSON with its position.
    let map = d.join("log_map_archive_x.json");
    std::fs::write(&map, r#"{"lane_segments": {}, "pedestrian_crossings": {"5": {"id": 6, "edge1": [], "edge2": []}}, "drivable_areas": {}}"#).unwrap();
    let e = read_log_map(&map).unwrap_err().to_string();
    assert!(
        e.contains("log_map_archive_x.json: pedestrian_crossings[\"5\"] holds id 6"),
        "{e}"
    );
    std::fs::write(&map, r#"{"lane_segments": {"1": {"id": 1}}}"#).unwrap();
    let e = read_log_map(&map).unwrap_err().to_string();
    assert!(
        e.contains("log_map_archive_x.json: not a valid AV2 map archive: missing field"),
        "{e}"
    );

    // A folder without its files.
    let e = read_scenario_dir(d).unwrap_err().to_string();
    assert!(e.contains("no scenario_<id>.parquet in this folder"), "{e}");
    assert!(Dataset::open(d, "no-such-split").is_err());
}

#[test]
fn scenes_that_av2_cannot_hold_are_not_written() {
    let dir = data().join("scenarios/0a0af725-fbc3-41de-b969-3be718f694e2");
    let out = tempfile::tempdir().unwrap();
    let mut scene = read_scenario_dir(&dir).unwrap();
    scene.scenario_id = "../escape".into();
    let e = write_scenario(&scene, out.path()).unwrap_err().to_string();
    assert!(e.contains("not a plain file name"), "{e}");

    let mut scene = read_scenario_dir(&dir).unwrap();
    for a in &mut scene.agents {
        a.category = AgentCategory::Scored;
    }
    let e = write_scenario(&scene, out.path()).unwrap_err().to_string();
    assert!(
        e.contains("exactly one focal agent, the scene has 0"),
        "{e}"
    );
    assert!(
        std::fs::read_dir(out.path()).unwrap().next().is_none(),
        "nothing written"
    );
}

#[test]
fn the_dataset_reads_lazily_in_folder_order() {
    let dataset = dataset();
    let ids: Vec<String> = dataset
        .iter()
        .map(|scene| scene.unwrap().scenario_id)
        .collect();
    let want: Vec<&str> = README_SCENARIOS.iter().map(|r| r.0).collect();
    assert_eq!(ids, want);
    // Timing (printed with --nocapture): one scene = one parquet + one JSON read and converted.
    let start = std::time::Instant::now();
    let mut rows = 0;
    for scene in dataset.iter() {
        rows += scene.unwrap().agents.len();
    }
    let per_scene = start.elapsed().as_secs_f64() * 1e3 / dataset.len() as f64;
    eprintln!(
        "read {} scenes ({rows} agents): {per_scene:.2} ms per scene",
        dataset.len()
    );
}

/// Writes every sample scenario back out (and the sensor-log maps with their derived centerlines),
/// with what we expect the official `av2` package to read from them, for
/// `tests/python/read_with_av2.py`:
///
/// ```text
/// LANET_AV2_EXPORT=/tmp/av2_out cargo test --release --test av2 export_for_the_python_check
/// python3 tests/python/read_with_av2.py /tmp/av2_out/scenarios --maps /tmp/av2_out/maps
/// ```
///
/// Without `LANET_AV2_EXPORT` it writes to a temporary folder and only checks that writing works.
#[test]
fn export_for_the_python_check() {
    let temp = tempfile::tempdir().unwrap();
    let out = std::env::var_os("LANET_AV2_EXPORT")
        .map(PathBuf::from)
        .unwrap_or_else(|| temp.path().to_path_buf());
    for dir in dataset().dirs() {
        let scene = validated(read_scenario_dir(dir).unwrap());
        let target = out.join("scenarios").join(&scene.scenario_id);
        write_scenario(&scene, &target).unwrap();
        let expected = expected_summary(&scene);
        std::fs::write(target.join("expected.json"), expected.to_string()).unwrap();
    }
    let maps = out.join("maps");
    std::fs::create_dir_all(&maps).unwrap();
    for path in std::fs::read_dir(data().join("maps")).unwrap() {
        let path = path.unwrap().path();
        let archive = LogMap::from_map(&read_log_map(&path).unwrap().to_map()).unwrap();
        lanet::scene::av2::write_log_map(&archive, &maps.join(path.file_name().unwrap())).unwrap();
    }
    assert_eq!(std::fs::read_dir(out.join("scenarios")).unwrap().count(), 7);
}

/// What the Python check compares the av2 package's view of a written scenario with.
fn expected_summary(scene: &Scene) -> serde_json::Value {
    let point = |p: &lanet::scene::Point| serde_json::json!([p.x, p.y, p.z]);
    let tracks: serde_json::Map<String, serde_json::Value> = scene
        .agents
        .iter()
        .map(|a| {
            let observed: Vec<(usize, &State)> = a
                .history
                .iter()
                .chain(a.future.iter().flatten())
                .enumerate()
                .filter(|(_, s)| s.observed)
                .collect();
            let (t, last) = observed[observed.len() - 1];
            let summary = serde_json::json!({
                "object_type": a.agent_type.as_str(),
                "category": a.category.index(),
                "num_states": observed.len(),
                "last": {"timestep": t, "x": last.x, "y": last.y, "heading": last.heading,
                         "vx": last.vx, "vy": last.vy},
            });
            (a.id.clone(), summary)
        })
        .collect();
    let archive = LogMap::from_map(&scene.map).unwrap();
    let lanes: serde_json::Map<String, serde_json::Value> = archive
        .lane_segments
        .iter()
        .map(|(id, l)| {
            let summary = serde_json::json!({
                "left_first": point(&l.left_lane_boundary[0]),
                "right_last": point(l.right_lane_boundary.last().unwrap()),
                "left_mark": l.left_lane_mark_type.as_str(),
                "right_mark": l.right_lane_mark_type.as_str(),
                "lane_type": l.lane_type.as_str(),
                "is_intersection": l.is_intersection,
                "predecessors": l.predecessors,
                "successors": l.successors,
                "left_neighbor_id": l.left_neighbor_id,
                "right_neighbor_id": l.right_neighbor_id,
            });
            (id.clone(), summary)
        })
        .collect();
    serde_json::json!({
        "scenario_id": scene.scenario_id,
        "city": scene.city,
        "start_timestamp_ns": scene.start_timestamp_ns,
        "focal_track_id": scene.focal().unwrap().id,
        "tracks": tracks,
        "lanes": lanes,
        "num_crosswalks": archive.pedestrian_crossings.len(),
        "num_drivable_areas": archive.drivable_areas.len(),
        "drivable_area_vertices": archive.drivable_areas.values().map(|a| a.area_boundary.len()).sum::<usize>(),
    })
}

#[test]
fn agents_follow_their_first_history_row_and_future_only_tracks_are_dropped() {
    // Not sorted like AV2: "b" shows up first with a future row; "c" is only in the future.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unsorted.parquet");
    let ids = ["b", "c", "a", "b"];
    let n = ids.len();
    let s = |v: &str| Arc::new(StringArray::from(vec![v; n])) as ArrayRef;
    let f = |v: f64| Arc::new(Float64Array::from(vec![v; n])) as ArrayRef;
    write_parquet(
        &path,
        vec![
            (
                "track_id",
                Arc::new(StringArray::from(ids.to_vec())) as ArrayRef,
            ),
            ("object_type", s("vehicle")),
            (
                "object_category",
                Arc::new(Int64Array::from(vec![0, 0, 3, 0])),
            ),
            ("timestep", Arc::new(Int64Array::from(vec![70, 80, 10, 20]))),
            ("position_x", f(1.0)),
            ("position_y", f(2.0)),
            ("heading", f(0.0)),
            ("velocity_x", f(0.0)),
            ("velocity_y", f(0.0)),
            ("scenario_id", s("u")),
            ("start_timestamp", f(5e16)),
            ("focal_track_id", s("a")),
            ("city", s("miami")),
        ],
    );
    let file = read_tracks(&path).unwrap();
    let order: Vec<&str> = file.tracks.iter().map(|t| t.id.as_str()).collect();
    assert_eq!(order, ["b", "c", "a"]);
    let agents = file.into_agents();
    let order: Vec<&str> = agents.iter().map(|a| a.id.as_str()).collect();
    assert_eq!(order, ["a", "b"]);
    let b = &agents[1];
    assert!(b.history[20].observed && b.future.as_ref().unwrap()[20].observed);
}

#[test]
fn a_scenario_folder_prefers_the_files_named_after_it() {
    let source = data().join("scenarios/0a0af725-fbc3-41de-b969-3be718f694e2");
    let (parquet, map) = scenario_files(&source).unwrap();
    let temp = tempfile::tempdir().unwrap();
    let dir = temp.path().join("0a0af725-fbc3-41de-b969-3be718f694e2");
    std::fs::create_dir(&dir).unwrap();
    for (file, copy) in [
        (&parquet, "scenario_other.parquet"),
        (&map, "log_map_archive_other.json"),
    ] {
        std::fs::copy(file, dir.join(file.file_name().unwrap())).unwrap();
        std::fs::copy(file, dir.join(copy)).unwrap();
    }
    assert_eq!(
        scenario_files(&dir).unwrap(),
        (
            dir.join(parquet.file_name().unwrap()),
            dir.join(map.file_name().unwrap())
        )
    );
    let renamed = temp.path().join("renamed");
    std::fs::rename(&dir, &renamed).unwrap();
    let e = scenario_files(&renamed).unwrap_err().to_string();
    assert!(
        e.contains("2 files match scenario_<id>.parquet: scenario_0a0af725"),
        "{e}"
    );
}

/// The 12 extra scenarios (`tests/data/av2/extra`, the training split of MODEL_CARD.md) read,
/// validate and round-trip as the fixtures do, with their README's city and track counts.
#[test]
fn the_extra_scenarios_read_validate_and_round_trip_with_their_readme_counts() {
    let readme = std::fs::read_to_string(data().join("extra/README.md")).unwrap();
    assert!(readme.contains("CC BY-NC-SA 4.0 by Argo AI"));
    let table: Vec<(String, String, usize)> = readme
        .lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            let tracks = cells.get(3)?.parse().ok()?;
            Some((cells[1].to_string(), cells[2].to_string(), tracks))
        })
        .collect();
    let extra = Dataset::open(&data(), "extra").unwrap();
    assert_eq!(extra.len(), 12);
    assert_eq!(table.len(), 12);
    let out = tempfile::tempdir().unwrap();
    for (dir, (id, city, tracks)) in extra.dirs().iter().zip(&table) {
        assert!(dir.ends_with(id), "{dir:?}");
        let (parquet, _) = scenario_files(dir).unwrap();
        let file = read_tracks(&parquet).unwrap();
        assert_eq!((&file.scenario_id, &file.city), (id, city));
        assert_eq!(file.tracks.len(), *tracks, "{id}: tracks in the file");
        assert!(file.has_future, "{id}");
        let scene = read_scenario_dir(dir).unwrap();
        let written = out.path().join(id);
        write_scenario(&scene, &written).unwrap();
        assert_eq!(read_scenario_dir(&written).unwrap(), scene, "{id}");
        let scene = validated(scene);
        let focal = scene.focal().expect("a focal agent");
        assert_eq!(focal.id, file.focal_track_id);
        // AV2 focal tracks cover all 110 steps (what the time-shifted training windows rely on).
        assert!(focal
            .history
            .iter()
            .chain(focal.future.iter().flatten())
            .all(|s| s.observed));
    }
}

/// `lanet inspect --stats` numbers on the fixture whose focal agent reports heading 0 for its whole
/// track while driving south-west: its wrong headings show, AV2 tracks have no gaps, and the focal
/// agent's right turn is seen from its positions.
#[test]
fn realism_stats_see_the_wrong_headings_of_a_real_fixture() {
    use lanet::scene::stats::RealismStats;
    let scene = validated(
        read_scenario_dir(&data().join("scenarios/01844147-17ff-4335-8186-c10c2b989260")).unwrap(),
    );
    let s = RealismStats::of([&scene]);
    assert_eq!(s.scenes, 1);
    assert_eq!(s.agents_per_scene.p50, scene.agents.len() as f64);
    assert_eq!(s.agents_by_category[&AgentCategory::Focal], 1);
    assert_eq!(s.agents_by_type[&AgentType::Vehicle], 21);
    // 18.5 % of the scene's moving states: the focal track's and a few others.
    assert!(
        (0.18..0.19).contains(&s.wrong_heading_share),
        "{}",
        s.wrong_heading_share
    );
    assert_eq!(s.scenes_with_wrong_headings, 1);
    assert_eq!((s.gap_length.n, s.tracks_with_gaps_share), (0, 0.0));
    assert_eq!(s.track_length.n, scene.agents.len());
    assert_eq!(s.focal.agents, 1);
    assert_eq!(
        (s.focal.turns_left, s.focal.turns_right, s.focal.stops),
        (0, 1, 0)
    );
    assert_eq!(s.crosswalks_per_scene.p50, 4.0);
    let lanes = scene
        .map
        .elements
        .iter()
        .filter(|e| e.kind.class() == ElementClass::LaneCenterline)
        .count();
    assert_eq!(s.lane_segments_per_scene.p50, lanes as f64);
    // Lane widths of a real city map: 2.8–3.9 m at p10…max.
    assert!(
        s.lane_width.p10 > 2.5 && s.lane_width.max < 4.0,
        "{:?}",
        s.lane_width
    );
    // Over all 19 real scenes the wrong headings are rarer: most trackers get headings right.
    let all: Vec<Scene> = ["scenarios", "extra"]
        .iter()
        .flat_map(|split| {
            let ds = Dataset::open(&data(), split).unwrap();
            ds.iter().map(|s| validated(s.unwrap())).collect::<Vec<_>>()
        })
        .collect();
    let s = RealismStats::of(&all);
    assert_eq!((s.scenes, s.focal.agents), (19, 17));
    assert!(
        (0.02..0.05).contains(&s.wrong_heading_share),
        "{}",
        s.wrong_heading_share
    );
}
