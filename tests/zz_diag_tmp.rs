use lanet::model::loss::{qcnet_loss, Targets};
use lanet::train::data::BatchMaker;
use lanet::train::{DataSource, Trainer};
#[test]
#[ignore]
fn diag() {
    let t = Trainer::resume(std::path::Path::new("/tmp/caip-run/step-0000500")).unwrap();
    let cfg = t.config().model.clone();
    let b = BatchMaker::new(&DataSource::Synthetic { seed: 1_000_000_000 }, &cfg, 8).unwrap().make(0).unwrap().batch;
    println!("train-mode loss {:.3}", t.loss(&b).unwrap());
    for theta in [None, Some(0.7f32), Some(2.0)] {
        let mut m = t.eval_model();
        if let Some(th) = theta {
            let dir = tempfile::tempdir().unwrap();
            t.save_weights(&dir.path().join("model.safetensors")).unwrap();
            cfg.save(&dir.path().join("config.json")).unwrap();
            m = lanet::eval::evaluate::load_model(dir.path(), Some(th)).unwrap();
        }
        let out = m.forward(&b.inputs, None).unwrap();
        let tg = Targets::from_inputs(&b.inputs, m.device()).unwrap();
        let p = qcnet_loss(&out, &tg, None).unwrap();
        let v = |x: &candle_core::Tensor| x.to_scalar::<f32>().unwrap();
        println!("eval-mode theta {theta:?}: total {:.3} prop {:.3} ref {:.3} cls {:.3} kept {:?}", v(&p.total), v(&p.reg_propose), v(&p.reg_refine), v(&p.cls), out.caip.pl2m);
    }
}
