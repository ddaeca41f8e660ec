//! Weights: loading a safetensors checkpoint under the reference names (strict: a missing, extra or
//! mis-shaped tensor is an error naming it) and building a freshly initialised `VarMap` for training.

use super::config::Config;
use super::gru::Gru;
use super::lanet::LaNet;
use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// A tensor map that remembers which names the model asked for, so that leftovers can be refused.
struct Tracking {
    file: String,
    tensors: Arc<HashMap<String, Tensor>>,
    used: Arc<Mutex<HashSet<String>>>,
    /// Tensors the model asked for that are absent or of another shape. The model is built on with
    /// zeros in their place, so that one error lists every problem rather than the first.
    problems: Arc<Mutex<Problems>>,
}

#[derive(Default)]
struct Problems {
    missing: Vec<String>,
    misshaped: Vec<String>,
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("weight loader lock poisoned".into())
}

impl SimpleBackend for Tracking {
    fn get(&self, s: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let Some(t) = self.tensors.get(name) else {
            self.problems
                .lock()
                .map_err(|_| poisoned())?
                .missing
                .push(name.to_string());
            return Tensor::zeros(s, dtype, dev);
        };
        if t.shape() != &s {
            self.used
                .lock()
                .map_err(|_| poisoned())?
                .insert(name.to_string());
            self.problems
                .lock()
                .map_err(|_| poisoned())?
                .misshaped
                .push(format!(
                    "{name} has shape {:?}, the model expects {:?}",
                    t.dims(),
                    s.dims()
                ));
            return Tensor::zeros(s, dtype, dev);
        }
        self.get_unchecked(name, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        let Some(t) = self.tensors.get(name) else {
            candle_core::bail!("{}: missing tensor {name}", self.file);
        };
        self.used
            .lock()
            .map_err(|_| poisoned())?
            .insert(name.to_string());
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// In the reference's self-attention layers `attn_prenorm_x_dst` is the same module as
/// `attn_prenorm_x_src`, saved under both names; our self layers read only the `_src` name.
fn alias_of(name: &str) -> Option<String> {
    name.contains(".attn_prenorm_x_dst.")
        .then(|| name.replace(".attn_prenorm_x_dst.", ".attn_prenorm_x_src."))
}

/// Loads `path` (safetensors, reference names) into a model of configuration `cfg`.
pub fn load(cfg: &Config, path: &Path, dev: &Device) -> Result<LaNet> {
    let file = path.display().to_string();
    let tensors = candle_core::safetensors::load(path, dev)
        .map_err(|e| candle_core::Error::Msg(format!("{file}: {e}")))?;
    from_tensors(cfg, tensors, &file, dev)
}

/// Builds a model from named tensors (`file` names the source in errors), refusing missing, extra
/// and mis-shaped tensors.
pub fn from_tensors(
    cfg: &Config,
    tensors: HashMap<String, Tensor>,
    file: &str,
    dev: &Device,
) -> Result<LaNet> {
    Ok(from_tensors_with_usage(cfg, tensors, file, dev)?.0)
}

/// At most this many names per kind of problem in a loading error (a checkpoint of another size
/// mis-shapes nearly every tensor).
const LISTED: usize = 20;

fn listing(what: &str, mut names: Vec<String>) -> Option<String> {
    if names.is_empty() {
        return None;
    }
    names.sort();
    let n = names.len();
    let more = n.saturating_sub(LISTED);
    names.truncate(LISTED);
    let tail = if more > 0 {
        format!(" (and {more} more)")
    } else {
        String::new()
    };
    Some(format!("{n} {what}: {}{tail}", names.join(", ")))
}

/// [`from_tensors`], also returning the names the model read: the tensors not among them are the
/// reference's duplicate names of shared self-attention pre-norms (checked equal to what was read).
pub fn from_tensors_with_usage(
    cfg: &Config,
    tensors: HashMap<String, Tensor>,
    file: &str,
    dev: &Device,
) -> Result<(LaNet, HashSet<String>)> {
    let tensors = Arc::new(tensors);
    let used = Arc::new(Mutex::new(HashSet::new()));
    let problems = Arc::new(Mutex::new(Problems::default()));
    let backend = Tracking {
        file: file.to_string(),
        tensors: tensors.clone(),
        used: used.clone(),
        problems: problems.clone(),
    };
    let model = LaNet::new(
        cfg,
        VarBuilder::from_backend(Box::new(backend), DType::F32, dev.clone()),
    )?;
    let used = std::mem::take(&mut *used.lock().map_err(|_| poisoned())?);
    let problems = std::mem::take(&mut *problems.lock().map_err(|_| poisoned())?);
    let mut extra = Vec::new();
    for (name, t) in tensors.iter() {
        if used.contains(name) {
            continue;
        }
        match alias_of(name) {
            Some(src) if used.contains(&src) => {
                let same = match tensors.get(&src) {
                    Some(s) if s.shape() == t.shape() => {
                        (t - s)?.abs()?.max_all()?.to_scalar::<f32>()? == 0.0
                    }
                    _ => false,
                };
                if !same {
                    candle_core::bail!("{file}: {name} differs from {src}, but a self-attention layer has one pre-norm");
                }
            }
            _ => extra.push(name.clone()),
        }
    }
    let report: Vec<String> = [
        listing("missing tensor(s)", problems.missing),
        listing("mis-shaped tensor(s)", problems.misshaped),
        listing("tensor(s) the model does not use", extra),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !report.is_empty() {
        // Not `bail!`: a loading error is for the user, without a backtrace of the loader.
        return Err(candle_core::Error::Msg(format!(
            "{file}: {}",
            report.join("; ")
        )));
    }
    Ok((model, used))
}

/// Replaces every CAIP threshold θ (tensors named `*.theta`) by `theta`, for threshold sweeps on
/// fixed weights (`lanet eval --caip-theta`, `lanet serve --caip-theta`, `lanet bench`); a large
/// value keeps every edge. Returns how many thresholds were replaced.
pub fn set_caip_theta(tensors: &mut HashMap<String, Tensor>, theta: f32) -> Result<usize> {
    let mut n = 0;
    for (name, t) in tensors.iter_mut() {
        if name.ends_with(".theta") {
            *t = t.ones_like()?.affine(theta as f64, 0.0)?;
            n += 1;
        }
    }
    Ok(n)
}

/// A freshly initialised model whose parameters live in `varmap` (for training), with the
/// reference initialisation: xavier-uniform Linear weights, zero biases, N(0, 0.02²) embeddings and
/// frequencies, LayerNorm 1/0, GRU recurrent weights orthogonal per gate block. Every value is
/// drawn from `seed` and the parameter's name ([`Seeded`]): the same seed gives the same model, bit
/// for bit, on every run.
pub fn init(cfg: &Config, varmap: &VarMap, dev: &Device, seed: u64) -> Result<LaNet> {
    let seeded = Seeded {
        varmap: varmap.clone(),
        seed,
    };
    let model = LaNet::new(
        cfg,
        VarBuilder::from_backend(Box::new(seeded), DType::F32, dev.clone()),
    )?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
    for (name, var) in data.iter() {
        if name.ends_with(Gru::RECURRENT_WEIGHT) {
            let (rows, cols) = var.dims2()?;
            let mut rng = generator(seed, name);
            let mut blocks = Vec::with_capacity(rows * cols);
            for _ in 0..rows / cols {
                blocks.extend(orthogonal(cols, &mut rng));
            }
            var.set(&Tensor::from_vec(blocks, (rows, cols), dev)?)?;
        }
    }
    Ok(model)
}

/// The variables of a [`VarMap`], each created on first use with values drawn by its `Init` from a
/// generator seeded by `seed` and the variable's name. candle's own `Init` draws from the CPU's
/// thread generator, which cannot be seeded (`Device::set_seed` fails on the CPU): a model
/// initialised through it differed on every run whatever the seed said, so a training run could
/// not be repeated and a test on a "seeded" random model saw a different model each time. Seeded
/// by name, a variable does not depend on the order the model creates them in.
struct Seeded {
    varmap: VarMap,
    seed: u64,
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = draw(&s, h, &mut generator(self.seed, name))?;
        let tensor = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = candle_core::Var::from_tensor(&tensor)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: a fresh model's variables need a shape and an init")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .is_ok_and(|data| data.contains_key(name))
    }
}

/// The generator of the variable `name` under `seed` (FNV-1a of the name, mixed with the seed).
fn generator(seed: u64, name: &str) -> rand_chacha::ChaCha8Rng {
    let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    rand_chacha::ChaCha8Rng::seed_from_u64(hash ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// `shape`'s values as `init` distributes them (candle's `Init::var`, drawn from `rng`).
fn draw(shape: &Shape, init: Init, rng: &mut rand_chacha::ChaCha8Rng) -> Result<Vec<f32>> {
    let n = shape.elem_count();
    let uniform = |lo: f64, up: f64, rng: &mut rand_chacha::ChaCha8Rng| -> Result<Vec<f32>> {
        let dist = rand::distr::Uniform::new(lo, up).map_err(candle_core::Error::wrap)?;
        Ok((0..n).map(|_| dist.sample(rng) as f32).collect())
    };
    let normal = |mean: f64, std: f64, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
        (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(rng);
                (mean + std * z) as f32
            })
            .collect()
    };
    match init {
        Init::Const(v) => Ok(vec![v as f32; n]),
        Init::Uniform { lo, up } => uniform(lo, up, rng),
        Init::Randn { mean, stdev } => Ok(normal(mean, stdev, rng)),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(-bound, bound, rng)
                }
                candle_nn::init::NormalOrUniform::Normal => Ok(normal(0.0, std, rng)),
            }
        }
    }
}

/// An inference copy of a model whose parameters live in `varmap`: plain (detached) tensors sharing
/// the variables' storage. Built from `Var`s directly, every forward would record the autograd graph
/// and keep all intermediates alive until the outputs are dropped (GBs of memory, page faults).
pub fn detached(cfg: &Config, varmap: &VarMap, dev: &Device) -> Result<LaNet> {
    let tensors: HashMap<String, Tensor> = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("varmap lock poisoned".into()))?;
        data.iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().detach()))
            .collect()
    };
    from_tensors(cfg, tensors, "varmap", dev)
}

/// A random n × n orthogonal matrix (row-major): Gram–Schmidt on a Gaussian matrix, in f64.
fn orthogonal(n: usize, rng: &mut rand_chacha::ChaCha8Rng) -> Vec<f32> {
    let mut rows: Vec<Vec<f64>> = Vec::with_capacity(n);
    while rows.len() < n {
        let mut v: Vec<f64> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
        for _ in 0..2 {
            // Two passes of modified Gram–Schmidt keep the rows orthogonal to f64 precision.
            for r in &rows {
                let dot: f64 = v.iter().zip(r).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(r).for_each(|(a, b)| *a -= dot * b);
            }
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-6 {
            rows.push(v.into_iter().map(|a| a / norm).collect());
        }
    }
    rows.into_iter().flatten().map(|a| a as f32).collect()
}

/// Number of scalar parameters in `varmap`, in total and for names starting with `prefix`.
pub fn count_parameters(varmap: &VarMap, prefix: &str) -> usize {
    match varmap.data().lock() {
        Ok(data) => data
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, v)| v.elem_count())
            .sum(),
        // A poisoned lock means a panic elsewhere already; report nothing rather than panic again.
        Err(_) => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(seed: u64) -> Vec<(String, Vec<f32>)> {
        let varmap = VarMap::new();
        init(&Config::small(), &varmap, &Device::Cpu, seed).unwrap();
        let data = varmap.data().lock().unwrap();
        let mut out: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(name, var)| {
                let flat = var.as_tensor().flatten_all().unwrap();
                (name.clone(), flat.to_vec1::<f32>().unwrap())
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    #[test]
    fn the_same_seed_gives_the_same_model_and_another_seed_another() {
        let (a, b, c) = (values(7), values(7), values(8));
        assert_eq!(a, b, "two models of seed 7 differ");
        // Every random parameter differs under another seed (the constant ones cannot).
        let random = |v: &[f32]| v.iter().any(|&x| x != v[0]);
        let differ = a
            .iter()
            .zip(&c)
            .filter(|((_, x), _)| random(x))
            .all(|((_, x), (_, y))| x != y);
        assert!(differ, "seeds 7 and 8 share a parameter");
        // The draws keep their distributions: xavier-uniform weights within their bound.
        let (name, w) = a
            .iter()
            .find(|(n, v)| n.ends_with(".weight") && random(v) && v.len() > 1000)
            .unwrap();
        let std = (w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32).sqrt();
        assert!(std > 0.0 && std < 1.0, "{name}: rms {std}");
    }
}
