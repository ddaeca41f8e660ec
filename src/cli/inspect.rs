//! `lanet inspect PATH…`: what is in a scenario, a map archive or a whole dataset split; with
//! `--stats`, the realism statistics of all the scenes given (`scene::stats`).

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use lanet::scene::av2;
use lanet::scene::stats::StatsBuilder;
use lanet::scene::summary::SceneSummary;
use lanet::scene::{ElementClass, Limits, Scene};

use super::args::scenario_dirs;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario folders, `scenario_<id>.parquet` files (the map is looked up beside them),
    /// `log_map_archive_*.json` maps, or folders of scenario folders (dataset splits).
    #[arg(required = true)]
    paths: Vec<PathBuf>,
    /// Print each summary as one JSON object per line instead of text.
    #[arg(long)]
    json: bool,
    /// Distributions over all the scenes of the paths (scenario folders or splits) instead of one
    /// summary per scene: motion, heading disagreement, map geometry, track gaps, focal behaviour.
    #[arg(long)]
    stats: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.stats {
        return print_stats(&args.paths, args.json);
    }
    for path in &args.paths {
        inspect(path, args.json)?;
    }
    Ok(())
}

fn print_stats(paths: &[PathBuf], json: bool) -> anyhow::Result<()> {
    let mut builder = StatsBuilder::new();
    for path in paths {
        for dir in scenario_dirs(path)? {
            let mut scene = av2::read_scenario_dir(&dir)?;
            scene
                .validate(&Limits::default())
                .with_context(|| format!("{}: invalid scene", dir.display()))?;
            builder.add(&scene);
        }
    }
    let stats = builder.finish();
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string_pretty(&stats)?)?;
    } else {
        writeln!(out, "{stats}")?;
    }
    Ok(())
}

fn inspect(path: &Path, json: bool) -> anyhow::Result<()> {
    if !path.exists() {
        anyhow::bail!("{}: no such file or directory", path.display());
    }
    if path.is_file() {
        return match path.extension().and_then(|e| e.to_str()) {
            Some("json") => inspect_map(path, json),
            Some("parquet") => {
                let dir = path.parent().unwrap_or(Path::new("."));
                let (_, map) = av2::scenario_files(dir)?;
                print_scene(av2::read_scenario(path, &map)?, dir, json)
            }
            _ => anyhow::bail!(
                "{}: expected a scenario_<id>.parquet, a log_map_archive_<id>.json or a folder",
                path.display()
            ),
        };
    }
    if av2::scenario_files(path).is_ok() {
        return print_scene(av2::read_scenario_dir(path)?, path, json);
    }
    // A folder of scenario folders: a dataset split (`<root>/<split>`).
    let (root, split) = match (path.parent(), path.file_name().and_then(|n| n.to_str())) {
        (Some(root), Some(split)) => (root, split),
        _ => (path, ""),
    };
    let dataset = av2::Dataset::open(root, split)?;
    if dataset.is_empty() {
        anyhow::bail!(
            "{}: holds neither a scenario (scenario_<id>.parquet + log_map_archive_<id>.json) nor scenario folders",
            path.display()
        );
    }
    for (dir, scene) in dataset.dirs().iter().zip(dataset.iter()) {
        print_scene(scene?, dir, json)?;
        if !json {
            writeln!(std::io::stdout())?;
        }
    }
    Ok(())
}

fn print_scene(mut scene: Scene, dir: &Path, json: bool) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    let report = scene
        .validate(&Limits::default())
        .with_context(|| format!("{}: invalid scene", dir.display()))?;
    let summary = SceneSummary::of(&scene);
    if json {
        writeln!(out, "{}", serde_json::to_string(&summary)?)?;
    } else {
        writeln!(out, "{summary}")?;
        if report.dropped_relations > 0 {
            writeln!(
                out,
                "  note         {} relations point outside the local map (dropped)",
                report.dropped_relations
            )?;
        }
    }
    Ok(())
}

fn inspect_map(path: &Path, json: bool) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    let log_map = av2::read_log_map(path)?;
    let map = log_map.to_map();
    if json {
        let counts: std::collections::BTreeMap<&str, usize> = ElementClass::ALL
            .iter()
            .map(|c| (c.as_str(), map.count(*c)))
            .collect();
        writeln!(
            out,
            "{}",
            serde_json::json!({
                "path": path.display().to_string(),
                "lane_segments": log_map.lane_segments.len(),
                "pedestrian_crossings": log_map.pedestrian_crossings.len(),
                "drivable_areas": log_map.drivable_areas.len(),
                "elements": counts,
                "points": map.num_points(),
                "relations": map.relations.len(),
            })
        )?;
    } else {
        writeln!(out, "map        {}", path.display())?;
        writeln!(
            out,
            "  archive      {} lane segments, {} crosswalks, {} drivable areas",
            log_map.lane_segments.len(),
            log_map.pedestrian_crossings.len(),
            log_map.drivable_areas.len()
        )?;
        for class in ElementClass::ALL {
            writeln!(out, "  {:<12} {}", class.as_str(), map.count(class))?;
        }
        writeln!(out, "  points       {}", map.num_points())?;
        writeln!(out, "  relations    {}", map.relations.len())?;
    }
    Ok(())
}
