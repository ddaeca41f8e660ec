//! The decoder with its targets split into groups that run side by side (inference on several
//! threads) against the whole scene at once (one thread): the same forecasts, heading head and
//! CAIP counts, and every group's matmul FLOPs counted.

mod common;

use candle_core::Tensor;
use common::{current_inputs, max_abs_diff, random_model};
use lanet::model::{Config, LaNet, ModelOutput};
use lanet::scene::synth::{self, SynthConfig};
use lanet::scene::Limits;

fn forward_on(net: &LaNet, threads: usize, cfg: &Config, seed: u64) -> ModelOutput {
    let mut scene = synth::generate(seed, &SynthConfig::default());
    scene.validate(&Limits::default()).unwrap();
    let inputs = current_inputs(&scene, cfg);
    assert!(inputs.targets.len() >= 3, "too few targets to split");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| net.forward(&inputs, None).unwrap())
}

/// max |a − b| / max(1, max |a|).
fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    max_abs_diff(a, b) / max_abs_diff(a, &a.zeros_like().unwrap()).max(1.0)
}

fn check(cfg: &Config, seed: u64) {
    // One model for both runs: its initialisation is not seeded throughout.
    let net = random_model(cfg, 3);
    let whole = forward_on(&net, 1, cfg, seed);
    let grouped = forward_on(&net, 3, cfg, seed);
    let pairs = [
        (
            "loc_propose_pos",
            &whole.loc_propose_pos,
            &grouped.loc_propose_pos,
        ),
        (
            "scale_propose_pos",
            &whole.scale_propose_pos,
            &grouped.scale_propose_pos,
        ),
        (
            "loc_refine_pos",
            &whole.loc_refine_pos,
            &grouped.loc_refine_pos,
        ),
        (
            "scale_refine_pos",
            &whole.scale_refine_pos,
            &grouped.scale_refine_pos,
        ),
        ("pi", &whole.pi, &grouped.pi),
    ];
    for (name, a, b) in pairs {
        let d = rel_diff(a, b);
        assert!(d < 1e-5, "{name}: groups differ from the whole by {d}");
    }
    match (&whole.heading, &grouped.heading) {
        (Some(a), Some(b)) => {
            for (x, y) in [
                (&a.loc_propose_head, &b.loc_propose_head),
                (&a.conc_propose_head, &b.conc_propose_head),
                (&a.loc_refine_head, &b.loc_refine_head),
                (&a.conc_refine_head, &b.conc_refine_head),
            ] {
                let d = rel_diff(x, y);
                assert!(d < 1e-5, "heading: groups differ from the whole by {d}");
            }
        }
        (None, None) => assert!(!cfg.output_head),
        _ => panic!("heading output present in one run only"),
    }
    assert_eq!(whole.caip.pl2m, grouped.caip.pl2m, "CAIP pl2m counts");
    if cfg.caip.is_some() {
        assert!(whole.caip.pl2m.is_some_and(|c| c.kept + c.pruned > 0));
    }
    // Groups that share a source each project it, so the grouped count is at least the whole's.
    let (w, g) = (
        whole.stage_times.decoder_flops,
        grouped.stage_times.decoder_flops,
    );
    assert!(w > 0 && g >= w, "decoder FLOPs: whole {w}, grouped {g}");
}

#[test]
fn grouped_targets_equal_the_whole_scene_small_with_caip_and_heading() {
    check(&Config::small(), 11);
}

#[test]
fn grouped_targets_equal_the_whole_scene_without_caip_or_heading() {
    let cfg = Config {
        caip: None,
        output_head: false,
        heading_repair: None,
        ..Config::small()
    };
    check(&cfg, 12);
}
