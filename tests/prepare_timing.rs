//! Micro-benchmark of the serving prepare path on the recorded workload (BENCHMARKS.md §2–7e): what
//! a prepare thread does per scene with the map already cached (decode and validate the agents, the
//! agents' graph on the cached map graph), per stage. Ignored by default (timings, not a check):
//!
//!   RAYON_NUM_THREADS=1 cargo test --release --test prepare_timing -- --ignored --nocapture
//!
//! It runs on a thread of a rayon pool of `RAYON_NUM_THREADS` threads, as a server's prepare runs on
//! its graph pool (`serve::prepare_pool`): with 2, each scene's edge sets split across the two (a
//! server at low load).

mod common;

use std::time::Instant;

use lanet::model::Config;
use lanet::scene::Limits;
use lanet::serve::convert::{self, MapSource};
use lanet::serve::lanet_backend::LanetPrepare;
use lanet::serve::pb::scene_request::MapSource as Source;
use lanet::serve::Prepare;

#[test]
#[ignore]
fn prepare_per_scene_on_the_recorded_workload() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small");
    let cfg = Config::load(&dir.join("config.json")).unwrap();
    let prepare = LanetPrepare::new(&cfg);
    let limits = Limits::default();
    let recorded = common::recorded::recorded();
    let maps: Vec<_> = recorded
        .iter()
        .map(|(_, r)| match &r.map_source {
            Some(Source::Map(m)) => (
                convert::map_id(m),
                convert::map_from_proto(m, "map").unwrap(),
            ),
            _ => panic!("recordings carry their map inline"),
        })
        .collect();
    let rounds = 40;
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    let (decode, graph) = pool.install(|| times(&prepare, &limits, &recorded, &maps, rounds));
    let n = (rounds * recorded.len()) as f64;
    println!(
        "per scene over {} scenes: map hash, decode + validate {:.3} ms, graph on the cached map {:.3} ms, \
         together {:.3} ms",
        n,
        1e3 * decode / n,
        1e3 * graph / n,
        1e3 * (decode + graph) / n
    );
}

/// Seconds spent decoding and building graphs over `rounds` rounds of the recorded scenes (a round
/// 0 before them fills the map cache, as a server's first scene per map does).
fn times(
    prepare: &LanetPrepare,
    limits: &Limits,
    recorded: &[(String, lanet::serve::pb::SceneRequest)],
    maps: &[(String, lanet::scene::Map)],
    rounds: usize,
) -> (f64, f64) {
    let (mut decode, mut graph) = (0.0, 0.0);
    for round in 0..=rounds {
        for ((_, req), (id, map)) in recorded.iter().zip(maps) {
            let t0 = Instant::now();
            // What the service does first: the inline map's content hash, then its stored copy.
            if let Some(Source::Map(m)) = &req.map_source {
                assert_eq!(&convert::map_id(m), id);
            }
            let decoded =
                convert::scene_from_request(req, map.clone(), MapSource::Inline, limits).unwrap();
            let t1 = Instant::now();
            let input = prepare
                .prepare_on_map(&decoded.scene, id, &decoded.targets)
                .unwrap();
            let t2 = Instant::now();
            std::hint::black_box(input);
            // Round 0 fills the map cache (as a server's first scene per map does).
            if round > 0 {
                decode += (t1 - t0).as_secs_f64();
                graph += (t2 - t1).as_secs_f64();
            }
        }
    }
    (decode, graph)
}
