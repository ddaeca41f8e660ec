//! `lanet import qcnet` on checkpoints saved by PyTorch Lightning from the official QCNet
//! LightningModule (`tests/data/qcnet-golden/`): the imported model folder computes what the
//! reference computed, at the fixture's size (a full training checkpoint) and at QCNet's Argoverse 2
//! size (a weights-only checkpoint); damaged or disagreeing checkpoints are refused with errors that
//! name the file and the problem. The damaged variants are made here from the real checkpoints by
//! rewriting one thing in their pickle and re-zipping them.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use lanet::graph::{Angles, SceneInputs, Targets};
use lanet::import::qcnet;
use lanet::model::{self, Config};
use lanet::serve::lanet_backend::LoadedModel;
use sha2::{Digest, Sha256};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn fixture(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/qcnet-golden")
        .join(name);
    assert!(p.exists(), "fixture {} is missing", p.display());
    p
}

fn sha256(path: &Path) -> String {
    Sha256::digest(std::fs::read(path).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The fixture scene as the reference saw it, edges in the reference's angle convention, built
/// with the graph settings of `cfg`.
fn inputs(cfg: &Config) -> SceneInputs {
    let f = model::golden::load_features(&fixture("inputs.safetensors")).unwrap();
    SceneInputs::build_with(
        f,
        &cfg.graph_config(Targets::PredictMask),
        Angles::Reference,
    )
}

/// (max |a − b|, max |a − b| / max |b|).
fn err(a: &Tensor, b: &Tensor) -> (f32, f32) {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    let abs = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max);
    (abs, abs / scale.max(1e-12))
}

fn check(name: &str, ours: &Tensor, theirs: &Tensor, rel_tol: f32, abs_tol: f32) {
    let (abs, rel) = err(ours, theirs);
    println!("{name:>20}: max abs err {abs:.3e}, max rel err {rel:.3e}");
    assert!(
        abs <= abs_tol && rel <= rel_tol,
        "{name}: max abs {abs:e}, rel {rel:e}"
    );
}

/// Imports `ckpt` into a fresh folder and loads it as the server does.
fn import(ckpt: &Path) -> (tempfile::TempDir, qcnet::Imported, LoadedModel) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("model");
    let imported = qcnet::import(ckpt, &out, false).unwrap();
    let preset = imported.config.preset_name();
    let loaded = LoadedModel::load(&out, "imported", preset).unwrap();
    (dir, imported, loaded)
}

/// The full training checkpoint of the fixture's weights: imported, it is the fixture's model
/// (`weights.safetensors` tensor for tensor, less the duplicate pre-norm names) and its forward
/// matches the reference's at the golden tolerances.
#[test]
fn h32_training_checkpoint_imports_and_matches_the_reference() {
    let ckpt = fixture("qcnet-h32.ckpt");
    let (dir, imported, loaded) = import(&ckpt);
    let cfg = &imported.config;
    assert_eq!(
        cfg,
        &Config::from_qcnet_json(&fixture("config.json")).unwrap()
    );
    let p = &imported.provenance;
    assert_eq!(p.source.file, "qcnet-h32.ckpt");
    assert_eq!(p.source.sha256, sha256(&ckpt));
    assert_eq!((p.epoch, p.global_step), (Some(1), Some(1)));
    assert_eq!(p.lightning_version.as_deref(), Some("2.6.6"));
    for key in ["optimizer_states", "lr_schedulers", "callbacks", "loops"] {
        assert!(p.checkpoint_keys.iter().any(|k| k == key), "{key}");
    }
    assert_eq!(p.hyper_parameters["hidden_dim"], 32);
    assert_eq!(p.hyper_parameters["lr"], 0.0005);
    assert!(imported.unknown_hyper_parameters.is_empty());
    // The folder's files, as the model-folder loaders read them.
    let out = dir.path().join("model");
    assert_eq!(&Config::load(&out.join("config.json")).unwrap(), cfg);
    let written =
        candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    let golden =
        candle_core::safetensors::load(fixture("weights.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(golden.len(), 949);
    for (name, t) in &golden {
        match written.get(name) {
            Some(w) => assert_eq!(err(w, t).0, 0.0, "{name}"),
            None => assert!(name.contains(".attn_prenorm_x_dst."), "{name} not written"),
        }
    }
    assert_eq!(written.len(), imported.tensors);
    assert_eq!(loaded.info.parameter_count, 488_201);
    assert_eq!(
        loaded.info.source_sha256.as_deref(),
        Some(p.source.sha256.as_str())
    );

    let inputs = inputs(cfg);
    let out = loaded.model.forward(&inputs, None).unwrap();
    let gold =
        candle_core::safetensors::load(fixture("outputs.safetensors"), &Device::Cpu).unwrap();
    let targets = Tensor::from_slice(&inputs.targets, inputs.targets.len(), &Device::Cpu).unwrap();
    let pick = |n: &str| gold[n].index_select(&targets, 0).unwrap();
    let d = cfg.hidden_dim;
    check(
        "scene_enc.x_pt",
        &out.map.x_pt,
        &gold["scene_enc.x_pt"],
        1e-4,
        1e-3,
    );
    let x_pl = gold["scene_enc.x_pl"]
        .narrow(1, 0, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    check("scene_enc.x_pl", &out.map.x_pl, &x_pl, 1e-4, 1e-3);
    let x_a = gold["scene_enc.x_a"].reshape(((), d)).unwrap();
    check("scene_enc.x_a", &out.x_a, &x_a, 1e-4, 1e-3);
    for (name, ours) in [
        ("loc_propose_pos", &out.loc_propose_pos),
        ("scale_propose_pos", &out.scale_propose_pos),
        ("loc_refine_pos", &out.loc_refine_pos),
        ("scale_refine_pos", &out.scale_refine_pos),
        ("pi", &out.pi),
    ] {
        check(name, ours, &pick(&format!("pred.{name}")), 1e-4, 1e-3);
    }
}

/// QCNet's Argoverse 2 configuration (the size of the published weights), weights-only: imported,
/// it is the `qcnet` preset with 7,660,673 parameters, and its forward is the reference's.
#[test]
fn av2_weights_only_checkpoint_imports_and_matches_the_reference() {
    let ckpt = fixture("qcnet-av2.ckpt");
    let (_dir, imported, loaded) = import(&ckpt);
    let cfg = &imported.config;
    // Exactly the preset (dropout included), so the server reports preset `qcnet`.
    assert_eq!(cfg, &Config::qcnet());
    assert_eq!(imported.parameters, 7_660_673);
    assert_eq!(loaded.info.parameter_count, 7_660_673);
    assert_eq!(loaded.info.preset, "qcnet");
    assert_eq!(loaded.info.source_sha256, Some(sha256(&ckpt)));
    let p = &imported.provenance;
    assert!(!p.checkpoint_keys.iter().any(|k| k == "optimizer_states"));
    assert_eq!(p.epoch, Some(0));

    let inputs = inputs(cfg);
    let out = loaded.model.forward(&inputs, None).unwrap();
    let gold =
        candle_core::safetensors::load(fixture("outputs-av2.safetensors"), &Device::Cpu).unwrap();
    let targets = Tensor::from_slice(&inputs.targets, inputs.targets.len(), &Device::Cpu).unwrap();
    let pick = |n: &str| gold[n].index_select(&targets, 0).unwrap();
    let x_pl = gold["scene_enc.x_pl"]
        .narrow(1, 0, 1)
        .unwrap()
        .squeeze(1)
        .unwrap();
    check("scene_enc.x_pl", &out.map.x_pl, &x_pl, 1e-4, f32::INFINITY);
    let x_a = gold["scene_enc.x_a"].reshape(((), 128)).unwrap();
    check("scene_enc.x_a", &out.x_a, &x_a, 1e-4, f32::INFINITY);
    for (name, ours) in [
        ("loc_propose_pos", &out.loc_propose_pos),
        ("loc_refine_pos", &out.loc_refine_pos),
        ("scale_propose_pos", &out.scale_propose_pos),
        ("scale_refine_pos", &out.scale_refine_pos),
    ] {
        // Metres.
        check(
            name,
            ours,
            &pick(&format!("pred.{name}")),
            f32::INFINITY,
            1e-3,
        );
    }
    let softmax = |t: &Tensor| candle_nn::ops::softmax_last_dim(t).unwrap();
    check(
        "softmax(pi)",
        &softmax(&out.pi),
        &softmax(&pick("pred.pi")),
        f32::INFINITY,
        1e-4,
    );
}

/// The checkpoint `src` with its pickle rewritten by `edit`, re-zipped (entries stored, as torch
/// writes them) into `dir/name`.
fn rewritten(src: &Path, dir: &Path, name: &str, edit: impl FnOnce(&mut Vec<u8>)) -> PathBuf {
    let mut zip = zip::ZipArchive::new(std::fs::File::open(src).unwrap()).unwrap();
    let out = dir.join(name);
    let mut w = zip::ZipWriter::new(std::fs::File::create(&out).unwrap());
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut edit = Some(edit);
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).unwrap();
        let name = entry.name().unwrap().to_string();
        let mut bytes = Vec::new();
        entry.read_to_end(&mut bytes).unwrap();
        if name.ends_with("/data.pkl") {
            (edit.take().unwrap())(&mut bytes);
        }
        w.start_file(name, options).unwrap();
        w.write_all(&bytes).unwrap();
    }
    w.finish().unwrap();
    assert!(edit.is_none(), "no data.pkl in {}", src.display());
    out
}

/// Replaces `from` by `to` (same length: the pickle stays well-formed) at its first occurrence
/// in or a few bytes after the only occurrence of `anchor`.
fn patch(data: &mut [u8], anchor: &[u8], from: &[u8], to: &[u8]) {
    assert_eq!(from.len(), to.len());
    let hits: Vec<usize> = data
        .windows(anchor.len())
        .enumerate()
        .filter(|(_, w)| *w == anchor)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(
        hits.len(),
        1,
        "anchor {:?}",
        String::from_utf8_lossy(anchor)
    );
    let start = hits[0];
    let window = &data[start..(start + anchor.len() + 64).min(data.len())];
    let at = start
        + window
            .windows(from.len())
            .position(|w| w == from)
            .unwrap_or_else(|| panic!("{from:?} not after the anchor"));
    data[at..at + from.len()].copy_from_slice(to);
}

/// A pickled string key (BINUNICODE) as it appears in the checkpoint.
fn key(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend_from_slice(&(s.len() as u32).to_le_bytes());
    v.extend_from_slice(s.as_bytes());
    v
}

fn import_err(ckpt: &Path) -> String {
    let out = ckpt.with_extension("out");
    let e = format!("{:#}", qcnet::import(ckpt, &out, false).unwrap_err());
    assert!(
        e.contains(&ckpt.display().to_string()),
        "the error does not name the file: {e}"
    );
    assert!(!out.join("model.safetensors").exists(), "{e}");
    println!("{e}");
    e
}

#[test]
fn truncated_and_foreign_files_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("qcnet-h32.ckpt")).unwrap();
    for (name, content) in [
        ("half.ckpt", bytes[..bytes.len() / 2].to_vec()),
        ("tail-cut.ckpt", bytes[..bytes.len() - 100].to_vec()),
        ("empty.ckpt", Vec::new()),
        (
            "safetensors.ckpt",
            std::fs::read(fixture("weights.safetensors")).unwrap(),
        ),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, content).unwrap();
        let e = import_err(&path);
        assert!(e.contains("not a PyTorch checkpoint"), "{e}");
    }
    let e = import_err(&dir.path().join("absent.ckpt"));
    assert!(e.contains("cannot read"), "{e}");
    // A well-formed archive whose pickle stops half-way.
    let cut = rewritten(
        &fixture("qcnet-h32.ckpt"),
        dir.path(),
        "cut-pickle.ckpt",
        |d| d.truncate(d.len() / 2),
    );
    let e = import_err(&cut);
    assert!(e.contains("data.pkl: unreadable pickle"), "{e}");
}

#[test]
fn renamed_and_reshaped_tensors_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("qcnet-h32.ckpt");
    let name = "decoder.to_pi.mlp.3.weight";
    let renamed = rewritten(&src, dir.path(), "renamed.ckpt", |d| {
        patch(d, &key(name), b"weight", b"weighX")
    });
    let e = import_err(&renamed);
    assert!(
        e.contains("1 missing tensor(s): decoder.to_pi.mlp.3.weight"),
        "{e}"
    );
    assert!(
        e.contains("1 tensor(s) the model does not use: decoder.to_pi.mlp.3.weighX"),
        "{e}"
    );
    // Size (1, 32) → (1, 16): still inside its storage, but not the shape the model has.
    let reshaped = rewritten(&src, dir.path(), "reshaped.ckpt", |d| {
        patch(d, &key(name), b"K\x01K\x20\x86", b"K\x01K\x10\x86")
    });
    let e = import_err(&reshaped);
    assert!(
        e.contains("1 mis-shaped tensor(s): decoder.to_pi.mlp.3.weight has shape [1, 16], the model expects [1, 32]"),
        "{e}"
    );
    // Size (1, 32) → (1, 33): reaches past the storage.
    let overrun = rewritten(&src, dir.path(), "overrun.ckpt", |d| {
        patch(d, &key(name), b"K\x01K\x20\x86", b"K\x01K\x21\x86")
    });
    let e = import_err(&overrun);
    assert!(e.contains(name) && e.contains("past the storage"), "{e}");
}

#[test]
fn hyper_parameters_that_disagree_with_the_tensors_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    // hidden_dim 64 over hidden-128 tensors.
    let h64 = rewritten(&fixture("qcnet-av2.ckpt"), dir.path(), "h64.ckpt", |d| {
        patch(d, &key("hidden_dim"), b"K\x80", b"K\x40")
    });
    let e = import_err(&h64);
    assert!(
        e.contains("mis-shaped tensor(s)") && e.contains("hidden_dim 64"),
        "{e}"
    );
    assert!(e.contains("the model expects [64"), "{e}");
    // The heading head switched on over a checkpoint trained without it.
    let head = rewritten(&fixture("qcnet-h32.ckpt"), dir.path(), "head.ckpt", |d| {
        patch(d, &key("output_head"), b"\x89", b"\x88")
    });
    let e = import_err(&head);
    assert!(
        e.contains("missing tensor(s)") && e.contains("decoder.to_loc_propose_head"),
        "{e}"
    );
    assert!(
        e.contains("decoder.y_emb") && e.contains("output_head true"),
        "{e}"
    );
}

#[test]
fn unsupported_hyper_parameters_are_refused_naming_key_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("qcnet-h32.ckpt");
    for (name, anchor, from, to, want) in [
        (
            "dataset.ckpt",
            key("dataset"),
            &b"argoverse_v2"[..],
            &b"argoverse_v1"[..],
            "hyper-parameter dataset = \"argoverse_v1\" is not supported",
        ),
        (
            "input.ckpt",
            key("input_dim"),
            b"K\x02",
            b"K\x03",
            "hyper-parameter input_dim = 3 is not supported",
        ),
        (
            "output.ckpt",
            key("output_dim"),
            b"K\x02",
            b"K\x03",
            "hyper-parameter output_dim = 3 is not supported",
        ),
        (
            "history.ckpt",
            key("num_historical_steps"),
            b"K\x32",
            b"K\x14",
            "hyper-parameter num_historical_steps = 20 is not supported",
        ),
    ] {
        let ckpt = rewritten(&src, dir.path(), name, |d| patch(d, &anchor, from, to));
        let e = import_err(&ckpt);
        assert!(e.contains(want), "{e}");
    }
}

/// An existing model folder is not overwritten without being asked to.
#[test]
fn import_does_not_overwrite_a_model_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("model.safetensors"), b"keep").unwrap();
    let ckpt = fixture("qcnet-h32.ckpt");
    let e = qcnet::import(&ckpt, &out, false).unwrap_err().to_string();
    assert!(e.contains("already exists"), "{e}");
    assert_eq!(
        std::fs::read(out.join("model.safetensors")).unwrap(),
        b"keep"
    );
    qcnet::import(&ckpt, &out, true).unwrap();
    let t: HashMap<String, Tensor> =
        candle_core::safetensors::load(out.join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(t.contains_key("decoder.to_pi.mlp.3.weight"));
}

/// The imported AV2-size folder served over gRPC: `GetModelInfo` says what it is (preset `qcnet`,
/// its parameter count, the checkpoint's SHA-256) and a recorded real scene gets QCNet's forecasts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imported_folder_serves_and_reports_its_source() {
    use lanet::serve::pb::{self, predictor_client::PredictorClient};
    use lanet::serve::{ServeConfig, Server};
    use prost::Message;
    let limit = std::time::Duration::from_secs(120);
    let ckpt = fixture("qcnet-av2.ckpt");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("qcnet-av2");
    qcnet::import(&ckpt, &out, false).unwrap();
    let loaded = LoadedModel::load(&out, "qcnet-av2", "qcnet").unwrap();
    let (prepare, backend, info) = loaded.into_parts();
    let config = ServeConfig {
        addr: "127.0.0.1:0".parse().unwrap(),
        metrics_addr: "127.0.0.1:0".parse().unwrap(),
        ..ServeConfig::default()
    };
    let server = Server::start(&config, prepare, backend, info)
        .await
        .unwrap();
    let endpoint =
        tonic::transport::Channel::from_shared(format!("http://{}", server.addr())).unwrap();
    let channel = tokio::time::timeout(limit, endpoint.connect())
        .await
        .unwrap();
    let mut c = PredictorClient::new(channel.unwrap());
    let info = tokio::time::timeout(limit, c.get_model_info(pb::GetModelInfoRequest {}))
        .await
        .unwrap()
        .unwrap()
        .into_inner();
    assert_eq!(info.preset, "qcnet");
    assert_eq!(info.parameter_count, 7_660_673);
    assert_eq!(info.source_sha256, sha256(&ckpt));
    assert!(info.model_id.starts_with("qcnet-av2@"), "{}", info.model_id);
    assert_eq!(info.caip_theta, None);
    let recorded = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/recorded/av2-0a1e6f0a-1817-4a98-b02e-db8c9327d151.pb");
    let req = pb::SceneRequest::decode(std::fs::read(&recorded).unwrap().as_slice()).unwrap();
    let t0 = std::time::Instant::now();
    let resp = tokio::time::timeout(limit, c.predict_one(req))
        .await
        .unwrap()
        .unwrap()
        .into_inner();
    println!("PredictOne: {:.2} s", t0.elapsed().as_secs_f64());
    assert_eq!(resp.model_id, info.model_id);
    assert!(!resp.agents.is_empty());
    for a in &resp.agents {
        assert_eq!(a.trajectories.len(), 6, "{}", a.agent_id);
        let p: f64 = a.trajectories.iter().map(|t| t.probability).sum();
        assert!((p - 1.0).abs() < 1e-5, "{}: {p}", a.agent_id);
        for t in &a.trajectories {
            assert_eq!(t.x.len(), 60);
            assert!(t.x.iter().chain(&t.y).all(|v| v.is_finite()));
        }
    }
    tokio::time::timeout(limit, server.shutdown())
        .await
        .unwrap()
        .unwrap();
}
