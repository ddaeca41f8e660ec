//! Pictures (`lanet::render`, `lanet render`, `--render` of predict and eval): known forecasts and
//! known lane marks must show up at the pixels the picture's own world → pixel transform gives.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use lanet::forecast::{Forecast, Mode};
use lanet::render::style::{self, Color};
use lanet::render::{compose, Options, Raster, SceneForecasts, View, Window};
use lanet::scene::{
    av2, Agent, AgentCategory, AgentType, ElementKind, LaneType, Limits, Map, MapElement, MarkType,
    Point, Scene, State, HISTORY_STEPS,
};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn lanet() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lanet"))
}

/// The real AV2 fixture these tests draw (Pittsburgh; it has a future, so ground truth too).
const SCENARIO: &str = "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca";

fn scenario_dir() -> PathBuf {
    root().join("tests/data/av2/scenarios").join(SCENARIO)
}

fn fixture() -> Scene {
    let mut scene = av2::read_scenario_dir(&scenario_dir()).expect("the AV2 fixture reads");
    scene.validate(&Limits::default()).unwrap();
    scene
}

/// Three modes from the focal agent's current position: straight ahead 40 m (most likely), veering
/// left and veering right.
fn known_forecast(scene: &Scene) -> (String, Forecast) {
    let focal = scene.focal().expect("a focal agent");
    let s = *focal.current().expect("observed now");
    let (sin, cos) = s.heading.sin_cos();
    let mode = |lateral: f64| -> Vec<[f64; 2]> {
        (1..=60)
            .map(|t| {
                let u = 40.0 * t as f64 / 60.0;
                let v = lateral * (t as f64 / 60.0).powi(2);
                [s.x + u * cos - v * sin, s.y + u * sin + v * cos]
            })
            .collect()
    };
    let f = Forecast {
        agent_id: focal.id.clone(),
        modes: vec![
            Mode::new(0.25, mode(12.0)),
            Mode::new(0.6, mode(0.0)),
            Mode::new(0.15, mode(-12.0)),
        ],
    };
    (focal.id.clone(), f)
}

fn pixel_at(raster: &Raster, view: &View, p: [f64; 2]) -> [u8; 4] {
    let [x, y] = view.to_pixel(p[0], p[1]);
    raster
        .pixel(x.floor() as u32, y.floor() as u32)
        .unwrap_or_else(|| panic!("world point {p:?} is outside the picture"))
}

fn distance(px: [u8; 4], c: Color) -> i32 {
    (px[0] as i32 - c.r as i32).abs()
        + (px[1] as i32 - c.g as i32).abs()
        + (px[2] as i32 - c.b as i32).abs()
}

/// Whether a pixel within one of `(x, y)` (pixels) has colour `c` (up to anti-aliasing rounding).
fn near_colour(raster: &Raster, x: f32, y: f32, c: Color) -> bool {
    let (cx, cy) = (x.floor() as i64, y.floor() as i64);
    (-1..=1).any(|dy| {
        (-1..=1).any(|dx| {
            let (px, py) = (cx + dx, cy + dy);
            px >= 0
                && py >= 0
                && raster
                    .pixel(px as u32, py as u32)
                    .is_some_and(|p| distance(p, c) <= 6)
        })
    })
}

/// Points every `step` metres along a polyline.
fn along(points: &[[f64; 2]], step: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    for w in points.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let n = (len / step).ceil().max(1.0) as usize;
        for i in 0..n {
            let t = i as f64 / n as f64;
            out.push([
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ]);
        }
    }
    out
}

#[test]
fn a_known_forecast_ends_where_the_view_puts_it_and_solid_marks_follow_their_polylines() {
    let scene = fixture();
    let (focal, forecast) = known_forecast(&scene);
    let forecasts: SceneForecasts = [(focal, forecast.clone())].into();
    let options = Options::default();
    let picture = compose(&scene, &forecasts, &options).unwrap();
    let view = *picture.view();
    let raster = picture.rasterize().unwrap();
    assert_eq!((raster.width(), raster.height()), (1024, 1024));
    let bare = compose(&scene, &SceneForecasts::new(), &options)
        .unwrap()
        .rasterize()
        .unwrap();

    // The most likely mode's endpoint is opaque forecast colour; without the forecast it is not.
    let best_end = *forecast.modes[1].positions.last().unwrap();
    let px = pixel_at(&raster, &view, best_end);
    assert_eq!(distance(px, style::FOCAL_FORECAST), 0, "{px:?}");
    assert!(distance(pixel_at(&bare, &view, best_end), style::FOCAL_FORECAST) > 60);
    // The other modes' endpoints are drawn translucent: nearer the forecast colour than the bare map.
    for m in [0, 2] {
        let end = *forecast.modes[m].positions.last().unwrap();
        let with = distance(pixel_at(&raster, &view, end), style::FOCAL_FORECAST);
        let without = distance(pixel_at(&bare, &view, end), style::FOCAL_FORECAST);
        assert!(with + 40 < without, "mode {m}: {with} vs {without}");
    }
    // Halfway along the best mode, the line itself.
    let mid = forecast.modes[1].positions[29];
    assert_eq!(
        distance(pixel_at(&raster, &view, mid), style::FOCAL_FORECAST),
        0
    );

    // Single solid marks: their colour lies along their polylines.
    let (mut samples, mut hits) = (0, 0);
    for e in &scene.map.elements {
        let ElementKind::LaneBoundary { mark_type } = e.kind else {
            continue;
        };
        let colour = match mark_type {
            MarkType::SolidWhite => style::MARK_WHITE,
            MarkType::SolidYellow => style::MARK_YELLOW,
            _ => continue,
        };
        let points: Vec<[f64; 2]> = e.points.iter().map(|p| [p.x, p.y]).collect();
        for p in along(&points, 1.0) {
            let [x, y] = view.to_pixel(p[0], p[1]);
            if !(4.0..1020.0).contains(&x) || !(4.0..1020.0).contains(&y) {
                continue;
            }
            samples += 1;
            hits += near_colour(&raster, x, y, colour) as usize;
        }
    }
    assert!(
        samples >= 30,
        "only {samples} samples of solid marks in view"
    );
    assert!(
        hits as f64 >= 0.85 * samples as f64,
        "{hits} of {samples} samples show the mark colour"
    );
}

/// A straight east–west road: a solid white mark at y = 0, a dashed yellow one at y = 10, a double
/// solid yellow one at y = 20.1, a centerline between, and one focal vehicle at (0, 5).
fn straight_road() -> Scene {
    let line = |id: u64, y: f64, kind: ElementKind| MapElement {
        id,
        kind,
        points: (0..=10)
            .map(|i| Point::new(-50.0 + 10.0 * i as f64, y))
            .collect(),
    };
    let mark = |mark_type| ElementKind::LaneBoundary { mark_type };
    let state = State {
        x: 0.0,
        y: 5.0,
        heading: 0.0,
        vx: 10.0,
        vy: 0.0,
        observed: true,
    };
    let mut history = vec![state; HISTORY_STEPS];
    for (t, s) in history.iter_mut().enumerate() {
        s.x = t as f64 - (HISTORY_STEPS - 1) as f64;
    }
    Scene {
        scenario_id: "straight".into(),
        city: "synthetic".into(),
        start_timestamp_ns: 0.0,
        agents: vec![Agent {
            id: "car".into(),
            agent_type: AgentType::Vehicle,
            category: AgentCategory::Focal,
            history,
            future: None,
        }],
        map: Map {
            elements: vec![
                line(1, 0.0, mark(MarkType::SolidWhite)),
                line(2, 10.0, mark(MarkType::DashedYellow)),
                line(3, 20.1, mark(MarkType::DoubleSolidYellow)),
                line(
                    4,
                    5.0,
                    ElementKind::LaneCenterline {
                        lane_type: LaneType::Vehicle,
                        is_intersection: false,
                    },
                ),
            ],
            relations: Vec::new(),
        },
    }
}

#[test]
fn marks_are_drawn_by_type_solid_dashed_and_double() {
    let scene = straight_road();
    let options = Options {
        width: 500,
        window: Window::Around {
            agent: None,
            size_m: 100.0,
        },
        notes: Vec::new(),
    };
    let picture = compose(&scene, &SceneForecasts::new(), &options).unwrap();
    let view = *picture.view();
    assert_eq!(view.px_per_m, 5.0);
    let raster = picture.rasterize().unwrap();
    // Inside the title and legend plates nothing of the map shows: sample the middle 60 m.
    let xs: Vec<f64> = (-30..=30).map(|x| x as f64 + 0.3).collect();
    let solid = xs
        .iter()
        .filter(|&&x| {
            let [px, py] = view.to_pixel(x, 0.0);
            near_colour(&raster, px, py, style::MARK_WHITE)
        })
        .count();
    assert_eq!(solid, xs.len(), "a solid mark has no gaps");
    let dashed = xs
        .iter()
        .filter(|&&x| {
            let [px, py] = view.to_pixel(x, 10.0);
            near_colour(&raster, px, py, style::MARK_YELLOW)
        })
        .count();
    // 3 m painted, 5 m not: about 3/8 of the samples (plus a pixel either side of each dash).
    let share = dashed as f64 / xs.len() as f64;
    assert!((0.25..0.6).contains(&share), "dashed share {share}");
    // The double mark: two yellow runs across it, with an unpainted row between.
    let [px, py] = view.to_pixel(0.0, 20.1);
    let yellowish: Vec<bool> = (-6..=6)
        .map(|dy| {
            let p = raster.pixel(px as u32, (py as i32 + dy) as u32).unwrap();
            distance(p, style::MARK_YELLOW) < 120
        })
        .collect();
    let runs = yellowish.windows(2).filter(|w| !w[0] && w[1]).count();
    assert_eq!(runs, 2, "{yellowish:?}");
    // Where nothing is drawn, the background.
    let [px, py] = view.to_pixel(0.0, -20.0);
    let p = raster.pixel(px as u32, py as u32).unwrap();
    assert_eq!(distance(p, style::BACKGROUND), 0);

    // The SVG holds the same marks: a dashed yellow polyline and a solid white one.
    let svg = picture.to_svg();
    assert!(svg.starts_with("<svg ") && svg.ends_with("</svg>\n"));
    let yellow = format!("stroke=\"{}\"", style::MARK_YELLOW.hex());
    assert!(svg
        .lines()
        .any(|l| l.contains(&yellow) && l.contains("stroke-dasharray")));
    let white = format!("stroke=\"{}\"", style::MARK_WHITE.hex());
    assert!(svg
        .lines()
        .any(|l| l.starts_with("<polyline") && l.contains(&white) && !l.contains("dasharray")));
}

#[test]
fn bad_forecasts_and_windows_are_refused() {
    let scene = straight_road();
    let bad = |f: Forecast| {
        let forecasts: SceneForecasts = [("car".to_string(), f)].into();
        compose(&scene, &forecasts, &Options::default())
            .unwrap_err()
            .to_string()
    };
    let e = bad(Forecast {
        agent_id: "car".into(),
        modes: vec![Mode::new(1.0, vec![[f64::NAN, 0.0]])],
    });
    assert!(e.contains("\"car\"") && e.contains("not finite"), "{e}");
    let e = bad(Forecast {
        agent_id: "car".into(),
        modes: vec![],
    });
    assert!(e.contains("at least one"), "{e}");
    let ghost: SceneForecasts = [(
        "ghost".to_string(),
        Forecast {
            agent_id: "ghost".into(),
            modes: vec![Mode::new(1.0, vec![[1.0, 0.0]])],
        },
    )]
    .into();
    let e = compose(&scene, &ghost, &Options::default()).unwrap_err();
    assert!(e.to_string().contains("ghost"), "{e}");
    let centred = Options {
        window: Window::Around {
            agent: Some("nobody".into()),
            size_m: 50.0,
        },
        ..Options::default()
    };
    let e = compose(&scene, &SceneForecasts::new(), &centred).unwrap_err();
    assert!(e.to_string().contains("nobody"), "{e}");
}

#[test]
fn the_whole_scene_fits_the_picture() {
    let scene = fixture();
    let options = Options {
        width: 600,
        window: Window::Whole,
        notes: Vec::new(),
    };
    let picture = compose(&scene, &SceneForecasts::new(), &options).unwrap();
    let view = *picture.view();
    for e in &scene.map.elements {
        for p in &e.points {
            let [x, y] = view.to_pixel(p.x, p.y);
            assert!(x >= 0.0 && x <= view.width as f32 && y >= 0.0 && y <= view.height as f32);
        }
    }
}

// ---------------------------------------------------------------- the command line

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("lanet runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("lanet runs");
    assert!(!out.status.success(), "{cmd:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A `lanet predict --json` line for request `id` with `forecast` for agent `agent`.
fn response_line(id: &str, agent: &str, f: &Forecast) -> String {
    let modes: Vec<serde_json::Value> = f
        .modes
        .iter()
        .map(|Mode { probability: p, positions: t, .. }| {
            let x: Vec<f64> = t.iter().map(|q| q[0]).collect();
            let y: Vec<f64> = t.iter().map(|q| q[1]).collect();
            serde_json::json!({"probability": p, "x": x, "y": y, "heading": [], "scale_forward": [], "scale_left": []})
        })
        .collect();
    serde_json::json!({
        "request_id": id, "model_id": "test", "map_id": "",
        "agents": [{"agent_id": agent, "trajectories": modes}],
        "timings": {}, "error": null,
    })
    .to_string()
}

#[test]
fn render_draws_a_recorded_request_with_a_predict_json_forecast() {
    let tmp = tempfile::tempdir().unwrap();
    let request = root().join(format!("tests/data/recorded/av2-{SCENARIO}.pb"));
    let scene = fixture();
    let (focal, forecast) = known_forecast(&scene);
    let json = tmp.path().join("forecast.jsonl");
    let id = format!("av2-{SCENARIO}");
    let lines = [
        response_line("another-scene", &focal, &forecast),
        response_line(&id, &focal, &forecast),
    ];
    std::fs::write(&json, lines.join("\n")).unwrap();
    let out = tmp.path().join("scene.png");
    run_ok(
        lanet()
            .arg("render")
            .arg(&request)
            .arg("--forecast")
            .arg(&json)
            .arg("--out")
            .arg(&out)
            .args(["--width", "800", "--window", "100"]),
    );
    let raster = Raster::decode_png(&std::fs::read(&out).unwrap()).unwrap();
    let s = scene.focal().unwrap().current().unwrap();
    let view = View::square([s.x, s.y], 100.0, 800);
    let end = *forecast.modes[1].positions.last().unwrap();
    assert_eq!(
        distance(pixel_at(&raster, &view, end), style::FOCAL_FORECAST),
        0
    );

    // Errors name the file and the problem.
    let e = run_err(
        lanet()
            .arg("render")
            .arg(scenario_dir())
            .arg("--forecast")
            .arg(&json)
            .arg("--out")
            .arg(&out),
    );
    assert!(
        e.contains("forecast.jsonl")
            && e.contains(&format!("no response for request \"{SCENARIO}\"")),
        "{e}"
    );
    std::fs::write(&json, "{\"request_id\": 3\n").unwrap();
    let e = run_err(
        lanet()
            .arg("render")
            .arg(&request)
            .arg("--forecast")
            .arg(&json)
            .arg("--out")
            .arg(&out),
    );
    assert!(e.contains("forecast.jsonl line 1: not JSON"), "{e}");
    let e = run_err(
        lanet()
            .arg("render")
            .arg(&request)
            .arg("--out")
            .arg(tmp.path().join("a.jpg")),
    );
    assert!(e.contains("a.jpg") && e.contains(".png or .svg"), "{e}");
    let e = run_err(
        lanet()
            .arg("render")
            .arg(tmp.path().join("nothing.pb"))
            .arg("--out")
            .arg(&out),
    );
    assert!(e.contains("nothing.pb: no such file"), "{e}");
}

#[test]
fn render_with_the_shipped_model_writes_svg() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("scene.svg");
    run_ok(
        lanet()
            .arg("render")
            .arg(scenario_dir())
            .arg("--model")
            .arg(root().join("models/lanet-small"))
            .arg("--out")
            .arg(&out)
            .args(["--threads", "2"]),
    );
    let svg = std::fs::read_to_string(&out).unwrap();
    let focal = format!("stroke=\"{}\"", style::FOCAL_FORECAST.hex());
    // Six modes of the focal agent, plus the legend's sample line.
    let lines = svg.lines().filter(|l| l.contains(&focal)).count();
    assert!(lines >= 7, "{lines} focal forecast lines");
    let truth = format!("stroke=\"{}\"", style::GROUND_TRUTH.hex());
    assert!(svg.contains(&truth), "the scenario's future is drawn");
}

#[test]
fn eval_render_draws_the_worst_focal_agents_worst_first() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("worst");
    let stdout = run_ok(
        lanet()
            .arg("eval")
            .arg("--model")
            .arg(root().join("models/lanet-small"))
            .arg("--av2")
            .arg(root().join("tests/data/av2/scenarios"))
            .arg("--render")
            .arg(&dir)
            .args(["--worst", "2", "--width", "400", "--threads", "2"]),
    );
    assert!(
        stdout.contains("drew the 2 worst focal forecasts"),
        "{stdout}"
    );
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 2, "{names:?}");
    let fde = |name: &str| -> f64 {
        let (_, rest) = name.split_once("-minFDE6-").unwrap();
        rest.trim_end_matches("m.png").parse().unwrap()
    };
    assert!(
        names[0].starts_with("01-") && names[1].starts_with("02-"),
        "{names:?}"
    );
    assert!(fde(&names[0]) >= fde(&names[1]), "{names:?}");
    for n in &names {
        let raster = Raster::decode_png(&std::fs::read(dir.join(n)).unwrap()).unwrap();
        assert_eq!(raster.width(), 400);
    }
    // --render needs a model to rank.
    let e = run_err(
        lanet()
            .arg("eval")
            .arg("--synthetic")
            .arg("1")
            .arg("--render")
            .arg(&dir),
    );
    assert!(e.contains("--model"), "{e}");
}

#[test]
fn predict_render_draws_each_response_over_its_scene() {
    use lanet::model::Config;
    use lanet::serve::lanet_backend::LoadedModel;
    use lanet::serve::{ServeConfig, Server};

    let runtime = tokio::runtime::Runtime::new().unwrap();
    let server = runtime.block_on(async {
        let dir = root().join("models/lanet-small");
        let cfg = Config::load(&dir.join("config.json")).unwrap();
        let (prepare, backend, info) = LoadedModel::load(&dir, "lanet-small", cfg.preset_name())
            .unwrap()
            .into_parts();
        let config = ServeConfig {
            addr: "127.0.0.1:0".parse().unwrap(),
            metrics_addr: "127.0.0.1:0".parse().unwrap(),
            ..ServeConfig::default()
        };
        Server::start(&config, prepare, backend, info)
            .await
            .unwrap()
    });
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pictures");
    let mut child = lanet()
        .arg("predict")
        .arg("--addr")
        .arg(format!("http://{}", server.addr()))
        .arg(root().join(format!("tests/data/recorded/av2-{SCENARIO}.pb")))
        .arg(scenario_dir())
        .arg("--render")
        .arg(&dir)
        .args(["--width", "300"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Bounded: the client gets two minutes.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("lanet predict did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    runtime.block_on(server.shutdown()).unwrap();
    assert!(status.success());
    for name in [format!("av2-{SCENARIO}.png"), format!("{SCENARIO}.png")] {
        let raster = Raster::decode_png(&std::fs::read(dir.join(&name)).unwrap()).unwrap();
        let mut forecast_pixels = 0;
        for y in 0..raster.height() {
            for x in 0..raster.width() {
                let p = raster.pixel(x, y).unwrap();
                forecast_pixels += (distance(p, style::FOCAL_FORECAST) == 0) as usize;
            }
        }
        assert!(
            forecast_pixels > 20,
            "{name}: {forecast_pixels} forecast pixels"
        );
    }
}
