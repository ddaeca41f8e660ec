//! `lanet eval`: AV2 metrics (K = 6 and K = 1, focal and all scored agents) of a model and the two
//! baselines on held-out synthetic scenes or AV2 scenario folders; optionally the challenge
//! submission file.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lanet::eval::evaluate::{evaluate_batched, load_model, Method, SceneForecasts, Scope};
use lanet::eval::metrics::{agent_metrics, Truth};
use lanet::eval::submission::{self, Prediction};
use lanet::forecast::Forecast;
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::{av2, AgentCategory, Limits, Scene};

use super::args::scenario_dirs;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Model folder (config.json + model.safetensors). Without it only the baselines are scored.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Evaluate on this many synthetic scenes, seeds `--seed`, `--seed + 1`, ….
    #[arg(long, value_name = "N", conflicts_with = "av2")]
    synthetic: Option<usize>,
    /// First synthetic seed (the default range is disjoint from `lanet train`'s training and
    /// validation seeds).
    #[arg(long, default_value_t = 2_000_000_000)]
    seed: u64,
    /// AV2 data: a scenario folder, or a folder of scenario folders (e.g. `<root>/val`). Repeatable.
    #[arg(long)]
    av2: Vec<PathBuf>,
    /// Write the focal agents' forecasts as an AV2 challenge submission (parquet).
    #[arg(long)]
    submission: Option<PathBuf>,
    /// Print the report as JSON instead of text.
    #[arg(long)]
    json: bool,
    /// Also write the report as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json_out: Option<PathBuf>,
    /// Replace the model's learned CAIP thresholds θ by this value (threshold sweeps; a large value
    /// keeps every edge).
    #[arg(long)]
    caip_theta: Option<f32>,
    /// Scenes per model forward (batched as the server batches them; the metrics do not change).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    #[command(flatten)]
    threads: super::args::Threads,
    /// Draw the model's worst focal forecasts (largest minFDE6) into this folder, one PNG each,
    /// named `<rank>-<scenario id>-minFDE6-<metres>m.png`.
    #[arg(long, value_name = "DIR", requires = "model")]
    render: Option<PathBuf>,
    /// How many of the worst focal agents --render draws [default: 10].
    #[arg(long, value_name = "N", requires = "render")]
    worst: Option<usize>,
    #[command(flatten)]
    picture: super::render::PictureArgs,
}

/// The `n` scenes whose focal agent the model forecast worst, worst first.
struct Worst {
    n: usize,
    /// (minFDE6, minADE6, scene, the model's forecasts of it).
    cases: Vec<(f64, f64, Scene, SceneForecasts)>,
    /// Focal agents scored.
    seen: usize,
}

impl Worst {
    fn add(&mut self, scene: &Scene, forecasts: &SceneForecasts) {
        let Some(focal) = scene.focal() else {
            return;
        };
        let (Some(truth), Some(f)) = (Truth::of(focal), forecasts.get(&focal.id)) else {
            return;
        };
        let Some(m) = agent_metrics(f, &truth, 6) else {
            return;
        };
        self.seen += 1;
        let worse = |c: &(f64, f64, Scene, SceneForecasts)| m.fde > c.0;
        if self.cases.len() < self.n || self.cases.last().is_some_and(worse) {
            self.cases
                .push((m.fde, m.ade, scene.clone(), forecasts.clone()));
            self.cases.sort_by(|a, b| b.0.total_cmp(&a.0));
            self.cases.truncate(self.n);
        }
    }

    fn draw(&self, dir: &Path, picture: &super::render::PictureArgs) -> anyhow::Result<()> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
        for (rank, (fde, ade, scene, forecasts)) in self.cases.iter().enumerate() {
            let name = format!(
                "{:02}-{}-minFDE6-{fde:.2}m.png",
                rank + 1,
                super::render::file_stem(&scene.scenario_id)
            );
            let note = format!(
                "minFDE6 {fde:.2} m, minADE6 {ade:.2} m: #{} worst of {} focal agents",
                rank + 1,
                self.seen
            );
            super::render::write_picture(
                scene,
                forecasts,
                &picture.options(vec![note]),
                &dir.join(name),
            )?;
        }
        Ok(())
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    args.threads.set()?;
    let model = args
        .model
        .as_deref()
        .map(|m| load_model(m, args.caip_theta))
        .transpose()?;
    let scenes: Box<dyn Iterator<Item = anyhow::Result<Scene>>> =
        match (args.synthetic, args.av2.is_empty()) {
            (Some(n), true) => {
                Box::new(synth::generate_batch(args.seed, n, &SynthConfig::default()).map(Ok))
            }
            (None, false) => {
                let mut dirs = Vec::new();
                for p in &args.av2 {
                    dirs.extend(scenario_dirs(p)?);
                }
                Box::new(dirs.into_iter().map(|d| {
                    let mut s = av2::read_scenario_dir(&d)?;
                    s.validate(&Limits::default())
                        .with_context(|| format!("{}: invalid scenario", d.display()))?;
                    Ok(s)
                }))
            }
            _ => anyhow::bail!("give either --synthetic N or --av2 PATH"),
        };
    let mut predictions = Vec::new();
    let want_submission = args.submission.is_some();
    if want_submission && model.is_none() {
        anyhow::bail!("--submission needs --model");
    }
    let mut worst = Worst {
        n: args.worst.unwrap_or(10),
        cases: Vec::new(),
        seen: 0,
    };
    let report = evaluate_batched(
        model.as_ref(),
        scenes,
        args.batch as usize,
        |scene, forecasts| {
            if args.render.is_some() {
                worst.add(scene, forecasts);
            }
            if !want_submission {
                return Ok(());
            }
            let focal = scene
                .agents
                .iter()
                .find(|a| a.category == AgentCategory::Focal)
                .with_context(|| {
                    format!("scene {}: no focal agent to submit", scene.scenario_id)
                })?;
            let f: &Forecast = forecasts.get(&focal.id).with_context(|| {
                format!(
                    "scene {}: the model has no forecast of the focal agent",
                    scene.scenario_id
                )
            })?;
            predictions.push(Prediction {
                scenario_id: scene.scenario_id.clone(),
                track_id: focal.id.clone(),
                forecast: f.clone(),
            });
            Ok(())
        },
    )?;
    let json = serde_json::to_string_pretty(&report)?;
    // With --json, stdout holds the one JSON document and notes go to stderr.
    let note = |text: String| {
        if args.json {
            eprintln!("{text}");
        } else {
            println!("{text}");
        }
    };
    if args.json {
        println!("{json}");
    } else {
        print_report(&report);
    }
    if let Some(path) = &args.submission {
        submission::write(path, &predictions)?;
        note(format!(
            "wrote {} focal forecasts to {}",
            predictions.len(),
            path.display()
        ));
    }
    if let Some(dir) = &args.render {
        worst.draw(dir, &args.picture)?;
        note(format!(
            "drew the {} worst focal forecasts into {}",
            worst.cases.len(),
            dir.display()
        ));
    }
    if let Some(path) = &args.json_out {
        std::fs::write(path, json).with_context(|| format!("{}: cannot write", path.display()))?;
    }
    Ok(())
}

/// The report as text: the metrics table and what the model's modes and CAIP did.
fn print_report(report: &lanet::eval::evaluate::Report) {
    print!("{}", report.table());
    println!("scenes {}", report.scenes);
    for scope in [Scope::Focal, Scope::Scored] {
        if let Some(r) = report.row(Method::Model, scope) {
            println!(
                "model {}: the most probable mode is the best of {} for {:.1} % of agents; mean probability of the best mode {:.3}",
                if scope == Scope::Focal { "focal" } else { "scored" },
                r.k6.k,
                100.0 * r.k6.top_is_best,
                r.k6.mean_p_best
            );
        }
    }
    if let Some(k) = report.caip_kept_fraction {
        println!("CAIP kept fraction (pl2m) {k:.3}");
    }
    if let Some(ms) = report.model_ms_per_scene {
        println!("model {ms:.0} ms/scene (graph building + forward)");
    }
}
