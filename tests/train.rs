//! Training: a tiny model's loss falls over a few dozen steps on fresh synthetic scenes, the run folder
//! holds a loadable model, checkpoints reload to the same outputs, and a resumed run continues
//! exactly as the uninterrupted one.

mod common;

use common::max_abs_diff;

use std::path::Path;

use candle_core::{Device, Tensor};
use lanet::eval::evaluate::load_model;
use lanet::graph::{Batch, SceneInputs};
use lanet::model::Config;
use lanet::train::data::{scene_inputs, BatchMaker};
use lanet::train::run::{self, checkpoint_dir};
use lanet::train::{DataSource, OptimConfig, TrainConfig, Trainer};

/// A model small enough for CI: every module of the small preset (LANet map, pt2pt, CAIP on pl2a and
/// pl2m, heading head), narrow and with short radii.
fn micro_model() -> Config {
    Config {
        hidden_dim: 16,
        num_heads: 2,
        head_dim: 8,
        num_freq_bands: 4,
        num_agent_layers: 1,
        num_dec_layers: 1,
        dropout: 0.0,
        pl2pl_radius: 30.0,
        pl2a_radius: 20.0,
        a2a_radius: 20.0,
        pl2m_radius: 40.0,
        a2m_radius: 40.0,
        max_neighbors: 16,
        time_span: 3,
        num_t2m_steps: 5,
        pt2pt: Some(lanet::model::Pt2ptConfig { k: 3 }),
        caip: Some(lanet::model::CaipConfig {
            theta: 0.7,
            tau: 0.1,
            lambda: 0.01,
            on_pl2a: true,
            hidden: 8,
        }),
        ..Config::small()
    }
}

fn train_config(steps: usize, batch_size: usize, checkpoint_every: usize) -> TrainConfig {
    TrainConfig {
        model: micro_model(),
        optim: OptimConfig {
            lr: 3e-3,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            warmup_steps: 3,
            total_steps: steps,
            min_lr: 1e-4,
            clip_norm: Some(5.0),
        },
        batch_size,
        init_seed: 7,
        data: DataSource::Synthetic {
            seed: 500,
            tracker_faults: false,
            fault_scale: 1.0,
        },
        val_seed: 1_000_000_000,
        val_count: 2,
        val_every: 0,
        checkpoint_every,
        init_from: None,
        val_av2: None,
        cls_at: Default::default(),
        cls_loss: Default::default(),
    }
}

fn tensors(path: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

#[test]
fn loss_falls_and_the_run_folder_holds_a_model() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = train_config(30, 1, 0);
    // A fixed held-out batch (seeds far from the training seeds 500..530).
    let held_out = BatchMaker::new(
        &DataSource::Synthetic {
            seed: 40_000,
            tracker_faults: false,
            fault_scale: 1.0,
        },
        &cfg.model,
        3,
    )
    .unwrap()
    .make(0)
    .unwrap()
    .batch;
    let mut trainer = Trainer::new(cfg).unwrap();
    let before = trainer.loss(&held_out).unwrap();
    let mut steps = 0;
    let report = run::run(&mut trainer, dir.path(), |e| {
        if let run::Event::Step(s) = e {
            assert!(s.loss.is_finite() && s.grad_norm.is_finite());
            assert!(s.caip_mean_weight.is_some() && s.caip_sparsity.is_some());
            steps += 1;
        }
    })
    .unwrap();
    assert_eq!(steps, 30);
    let after = trainer.loss(&held_out).unwrap();
    println!("held-out loss: before {before:.2}, after 30 steps {after:.2}");
    assert!(
        after < 0.85 * before,
        "held-out loss did not fall: {before:.2} → {after:.2}"
    );
    // The final validation ran in evaluation mode, where CAIP prunes and reports what it kept.
    assert_eq!(report.scenes, 2);
    assert!(report.caip_kept_fraction.is_some());
    // The folder is a model folder: config.json + model.safetensors load, with the trained config.
    for f in [
        "config.json",
        "train.json",
        "metrics.jsonl",
        "model.safetensors",
    ] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let lines = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(
        lines
            .lines()
            .filter(|l| l.contains("\"kind\":\"step\""))
            .count(),
        30
    );
    assert_eq!(
        lines
            .lines()
            .filter(|l| l.contains("\"kind\":\"validation\""))
            .count(),
        1
    );
    let model = load_model(dir.path(), None).unwrap();
    assert_eq!(model.config(), &micro_model());
}

#[test]
fn checkpoints_reload_and_resume_exactly() {
    let full = tempfile::tempdir().unwrap();
    let mut a = Trainer::new(train_config(4, 1, 2)).unwrap();
    run::run(&mut a, full.path(), |_| {}).unwrap();

    // A checkpoint reloads to the same outputs as the weights it was saved with.
    let resumed_end = Trainer::resume(&checkpoint_dir(full.path(), 4)).unwrap();
    assert_eq!(resumed_end.step_count(), 4);
    let mut scene = lanet::scene::synth::generate(77, &Default::default());
    let inputs: SceneInputs = scene_inputs(&mut scene, &micro_model()).unwrap().unwrap();
    let shipped = load_model(full.path(), None).unwrap();
    let x = shipped.forward(&inputs, None).unwrap();
    let y = resumed_end
        .eval_model()
        .unwrap()
        .forward(&inputs, None)
        .unwrap();
    assert_eq!(max_abs_diff(&x.loc_refine_pos, &y.loc_refine_pos), 0.0);
    assert_eq!(max_abs_diff(&x.pi, &y.pi), 0.0);

    // Resuming at step 2 in another folder replays steps 2 and 3 exactly: same weights bit for bit.
    let part = tempfile::tempdir().unwrap();
    let mut b = Trainer::resume(&checkpoint_dir(full.path(), 2)).unwrap();
    assert_eq!(b.step_count(), 2);
    run::run(&mut b, part.path(), |_| {}).unwrap();
    let (wa, wb) = (
        tensors(&full.path().join("model.safetensors")),
        tensors(&part.path().join("model.safetensors")),
    );
    assert_eq!(wa.len(), wb.len());
    for (name, t) in &wa {
        assert_eq!(
            max_abs_diff(t, &wb[name]),
            0.0,
            "{name} differs after resuming"
        );
    }
    // Moments were restored too: a run resumed without them would differ (checked above), and the
    // checkpoint refuses a file with a tensor missing.
    let ck = checkpoint_dir(full.path(), 2);
    let mut state = tensors(&ck.join("state.safetensors"));
    let victim = state.keys().find(|k| k.starts_with("m.")).unwrap().clone();
    state.remove(&victim);
    candle_core::safetensors::save(&state, ck.join("state.safetensors")).unwrap();
    let err = Trainer::resume(&ck).err().unwrap().to_string();
    assert!(err.contains("tensors") || err.contains("missing"), "{err}");
}

#[test]
fn batches_are_a_function_of_the_step() {
    let cfg = micro_model();
    let maker = BatchMaker::new(
        &DataSource::Synthetic {
            seed: 900,
            tracker_faults: false,
            fault_scale: 1.0,
        },
        &cfg,
        2,
    )
    .unwrap();
    let b1 = maker.make(3).unwrap();
    let b2 = maker.make(3).unwrap();
    assert_eq!(b1.batch, b2.batch);
    // Step 3 of batch size 2 holds seeds 906 and 907.
    let scenes: Vec<SceneInputs> = [906u64, 907]
        .iter()
        .map(|&s| {
            scene_inputs(
                &mut lanet::scene::synth::generate(s, &Default::default()),
                &cfg,
            )
            .unwrap()
            .unwrap()
        })
        .collect();
    assert_eq!(b1.batch, Batch::collate(&scenes));
    assert_ne!(maker.make(4).unwrap().batch, b1.batch);
}

#[test]
fn validation_seeds_must_not_overlap_training_seeds() {
    let mut cfg = train_config(10, 2, 0);
    cfg.data = DataSource::Synthetic {
        seed: 999_999_990,
        tracker_faults: false,
        fault_scale: 1.0,
    };
    let err = Trainer::new(cfg).err().unwrap().to_string();
    assert!(err.contains("overlap"), "{err}");
    assert!(DataSource::parse("av2:").is_err());
    assert!(DataSource::parse("synthetic:x").is_err());
    assert_eq!(
        DataSource::parse("synthetic:5").unwrap(),
        DataSource::Synthetic {
            seed: 5,
            tracker_faults: false,
            fault_scale: 1.0,
        }
    );
}

#[test]
fn av2_batches_cover_the_split_and_skip_test_scenes() {
    let split = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/av2/scenarios");
    let all = lanet::scene::av2::Dataset::open(split.parent().unwrap(), "scenarios").unwrap();
    let with_future = all
        .iter()
        .filter(|s| s.as_ref().unwrap().has_future())
        .count();
    assert!(
        with_future < all.len(),
        "the fixtures should include test-split scenes"
    );
    let source = DataSource::parse(&format!("av2:{}", split.display())).unwrap();
    // One batch of the split's size is one epoch: every scene once, in a seeded order.
    let maker = BatchMaker::new(&source, &micro_model(), all.len()).unwrap();
    let b = maker.make(0).unwrap();
    assert_eq!(b.batch.scenes.len(), with_future);
    assert_eq!(b.skipped, all.len() - with_future);
    assert_eq!(maker.make(0).unwrap().batch, b.batch);
    assert!(BatchMaker::new(
        &DataSource::Av2 {
            split_dir: split.join("no-such-split"),
            windows: false,
        },
        &micro_model(),
        2
    )
    .is_err());
}

fn av2_split(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/av2")
        .join(name)
}

#[test]
fn data_values_parse_with_weights_and_several_make_a_mix() {
    let (s, w) = DataSource::parse_weighted("synthetic:7@0.25", false).unwrap();
    assert_eq!(
        (s, w),
        (
            DataSource::Synthetic {
                seed: 7,
                tracker_faults: true,
                fault_scale: 1.0,
            },
            0.25
        )
    );
    let (s, w) = DataSource::parse_weighted("av2:/data/av2/train", true).unwrap();
    assert_eq!(
        (s, w),
        (
            DataSource::Av2 {
                split_dir: "/data/av2/train".into(),
                windows: false
            },
            1.0
        )
    );
    for bad in [
        "synthetic@0",
        "synthetic@-1",
        "synthetic@x",
        "av2:@2",
        "real:x",
    ] {
        assert!(DataSource::parse_weighted(bad, false).is_err(), "{bad}");
    }
    // One value is that source; several are a mix with their weights.
    let one = DataSource::from_args(&["synthetic:3".into()], false).unwrap();
    assert!(matches!(one, DataSource::Synthetic { seed: 3, .. }));
    let mix = DataSource::from_args(&["synthetic:3@2".into(), "av2:/x/y@1".into()], false).unwrap();
    let DataSource::Mix(parts) = &mix else {
        panic!("{mix:?}")
    };
    assert_eq!(
        parts.iter().map(|p| p.weight).collect::<Vec<_>>(),
        vec![2.0, 1.0]
    );
    // train.json files written before mixes existed still read (no faults, no windows).
    let old: DataSource = serde_json::from_str(r#"{"synthetic":{"seed":0}}"#).unwrap();
    assert_eq!(
        old,
        DataSource::Synthetic {
            seed: 0,
            tracker_faults: false,
            fault_scale: 1.0,
        }
    );
    // --fault-scale reaches every synthetic part of a mix.
    let DataSource::Mix(scaled) = mix.clone().with_fault_scale(3.0) else {
        panic!()
    };
    assert!(matches!(
        scaled[0].source,
        DataSource::Synthetic { fault_scale, .. } if fault_scale == 3.0
    ));
    let back: DataSource = serde_json::from_str(&serde_json::to_string(&mix).unwrap()).unwrap();
    assert_eq!(back, mix);
}

#[test]
fn a_mix_draws_scenes_from_every_source_by_weight_and_repeatably() {
    let mix = DataSource::from_args(
        &[
            "synthetic:100@1".into(),
            format!("av2:{}@3", av2_split("extra").display()),
        ],
        false,
    )
    .unwrap();
    let maker = BatchMaker::new(&mix, &micro_model(), 4).unwrap();
    let mut real = 0;
    let steps = 10;
    for step in 0..steps {
        let b = maker.make(step).unwrap();
        assert_eq!(b.batch.scenes.len() + b.skipped, 4);
        real += b.real;
    }
    // 40 scenes drawn 3 : 1, so 30 real expected; a fair draw lands well inside 20..=38.
    assert!((20..=38).contains(&real), "{real} real scenes of 40");
    assert_eq!(maker.make(3).unwrap().batch, maker.make(3).unwrap().batch);
    // Validation seeds inside the synthetic part's training range are refused as before.
    let mut cfg = train_config(10, 2, 0);
    cfg.data = DataSource::from_args(
        &[
            "synthetic:999999990".into(),
            format!("av2:{}", av2_split("extra").display()),
        ],
        false,
    )
    .unwrap();
    assert!(Trainer::new(cfg).is_err());
}

#[test]
fn shifted_windows_move_the_current_step_and_mask_what_runs_past_the_scenario() {
    use lanet::scene::{CURRENT_STEP, HISTORY_STEPS};
    use lanet::train::data::shifted_window;
    let dir = av2_split("extra").join("0a09b183-3553-4c85-9a12-976409e4aeab");
    let scene = lanet::scene::av2::read_scenario_dir(&dir).unwrap();
    assert_eq!(shifted_window(&scene, 0), scene);
    let track = |a: &lanet::scene::Agent| -> Vec<lanet::scene::State> {
        a.history
            .iter()
            .chain(a.future.iter().flatten())
            .copied()
            .collect()
    };
    let focal = scene.focal().unwrap();
    for shift in [-20i64, 15, 40] {
        let w = shifted_window(&scene, shift);
        let wf = w.focal().unwrap();
        let (orig, new) = (track(focal), track(wf));
        for (t, s) in new.iter().enumerate() {
            let k = t as i64 + shift;
            if (0..110).contains(&k) {
                assert_eq!(*s, orig[k as usize], "shift {shift}, step {t}");
            } else {
                assert!(!s.observed, "shift {shift}, step {t}");
            }
        }
        // Agents are those observed in the new history only.
        assert!(w.agents.iter().all(|a| a.observed_history() > 0));
        // The focal agent is a target, with exactly the future steps still inside the scenario.
        let mut w = w;
        let inputs = scene_inputs(&mut w, &micro_model()).unwrap().unwrap();
        let f = &inputs.features;
        let i = f.agent_ids.iter().position(|id| *id == focal.id).unwrap();
        assert!(inputs.targets.contains(&(i as u32)));
        let steps = lanet::graph::features::STEPS;
        let predicted = (HISTORY_STEPS..steps)
            .filter(|&t| f.agent_predict[i * steps + t])
            .count() as i64;
        assert_eq!(predicted, 60 - shift.max(0), "shift {shift}");
        assert!(f.agent_observed[i * steps + CURRENT_STEP]);
    }
}

#[test]
fn fine_tuning_starts_from_the_given_weights_and_validates_on_real_scenes() {
    let base = tempfile::tempdir().unwrap();
    let mut a = Trainer::new(train_config(2, 1, 0)).unwrap();
    run::run(&mut a, base.path(), |_| {}).unwrap();

    let mut cfg = train_config(1, 1, 0);
    cfg.init_seed = 99;
    cfg.init_from = Some(base.path().to_path_buf());
    cfg.val_av2 = Some(av2_split("scenarios"));
    // Before any step the weights are the base run's, not the seed's.
    let b = Trainer::new(cfg.clone()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    b.save_weights(&dir.path().join("w.safetensors")).unwrap();
    let (wa, wb) = (
        tensors(&base.path().join("model.safetensors")),
        tensors(&dir.path().join("w.safetensors")),
    );
    for (name, t) in &wa {
        assert_eq!(max_abs_diff(t, &wb[name]), 0.0, "{name}");
    }
    let mut b = b;
    let mut real = None;
    run::run(&mut b, dir.path(), |e| {
        if let run::Event::Validation {
            real: true, report, ..
        } = e
        {
            real = Some(report.scenes);
        }
    })
    .unwrap();
    // The 5 fixtures with a future (the 2 test-split scenes have nothing to score).
    assert_eq!(real, Some(5));
    let log = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(log.matches("\"kind\":\"validation_av2\"").count(), 1);
    // CAIP's sparsity weight is no parameter: a fine-tune may change it, and trains with its own.
    let mut sparser = cfg.clone();
    sparser.model.caip.as_mut().unwrap().lambda = 0.05;
    let c = Trainer::new(sparser).unwrap();
    assert_eq!(c.config().model.caip.as_ref().unwrap().lambda, 0.05);
    // Another model's folder is refused.
    cfg.model.pl2a_radius = 25.0;
    let err = Trainer::new(cfg).err().unwrap().to_string();
    assert!(err.contains("config.json"), "{err}");
}
