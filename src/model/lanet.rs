//! The top-level model: map encoder → agent encoder → decoder, plus the conversion of agent-frame
//! outputs to global-frame forecasts.

use super::agent_encoder::AgentEncoder;
use super::config::Config;
use super::decoder::{Decoder, HeadingOutput};
use super::map_encoder::{MapEncoder, MapEncoding};
use super::{CaipCounts, Mode};
use crate::forecast::{Forecast, Mode as ForecastMode};
use crate::graph::features::STEPS;
use crate::graph::{Batch, SceneInputs};
use crate::kernels::gemm::matmul_flops;
use crate::scene::CURRENT_STEP;
use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Clone, Debug)]
pub struct LaNet {
    cfg: Config,
    map_encoder: MapEncoder,
    agent_encoder: AgentEncoder,
    decoder: Decoder,
    device: Device,
    mode: Mode,
}

/// CAIP counts of one forward, per pruned edge set (`None` where CAIP does not run).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CaipStats {
    pub pl2a: Option<CaipCounts>,
    pub pl2m: Option<CaipCounts>,
}

impl CaipStats {
    /// Kept share of all CAIP-scored edges (pl2a and pl2m together); `None` without CAIP or edges.
    pub fn kept_fraction(&self) -> Option<f64> {
        let (kept, total) = [self.pl2a, self.pl2m]
            .into_iter()
            .flatten()
            .fold((0, 0), |(k, t), c| (k + c.kept, t + c.kept + c.pruned));
        (total > 0).then(|| kept as f64 / total as f64)
    }
}

/// Everything one forward produces, in the agents' own frames (x forward, y left, origin at the
/// current position): what training consumes. T = `targets.len()`, K modes, F future steps.
#[derive(Debug)]
pub struct ModelOutput {
    /// The decoded agents (indices into the features), in output row order.
    pub targets: Vec<u32>,
    /// [T, K, F, 2].
    pub loc_propose_pos: Tensor,
    pub scale_propose_pos: Tensor,
    pub loc_refine_pos: Tensor,
    pub scale_refine_pos: Tensor,
    /// [T, K] mode logits.
    pub pi: Tensor,
    /// [T, K, F] headings (relative to the current heading) and von Mises concentrations.
    pub heading: Option<HeadingOutput>,
    pub caip: CaipStats,
    /// Mean CAIP soft weight over all scored edges (training only): the sparsity term's input.
    pub caip_mean_weight: Option<Tensor>,
    /// The map encoding used (fresh or the one passed in).
    pub map: MapEncoding,
    /// [A·H, D] agent encoder output.
    pub x_a: Tensor,
    /// Wall time of the two stages this forward ran (the map encoder is timed by its caller: it
    /// may come from a cache). candle's CPU ops are eager, so a stage's time is its compute.
    pub stage_times: StageTimes,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub agent_encoder: std::time::Duration,
    pub decoder: std::time::Duration,
    /// Matmul FLOPs of each stage ([`crate::kernels::gemm::matmul_flops`]), for `lanet bench`.
    pub agent_encoder_flops: u64,
    pub decoder_flops: u64,
}

impl LaNet {
    /// Builds the model from a `VarBuilder` (safetensors for inference, a `VarMap` for training —
    /// see [`super::weights`]). Starts in [`Mode::Inference`].
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok(Self {
            cfg: cfg.clone(),
            map_encoder: MapEncoder::new(&vb.pp("encoder.map_encoder"), cfg)?,
            agent_encoder: AgentEncoder::new(&vb.pp("encoder.agent_encoder"), cfg)?,
            decoder: Decoder::new(&vb.pp("decoder"), cfg)?,
            device: vb.device().clone(),
            mode: Mode::Inference,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// How the next forwards compute ([`Mode`]).
    pub fn set_mode(&mut self, mode: Mode) {
        self.mode = mode;
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The agent-independent part; cache it per map and pass it to [`LaNet::forward`].
    pub fn encode_map(&self, inputs: &SceneInputs) -> Result<MapEncoding> {
        self.map_encoder.forward(inputs, &self.device, self.mode)
    }

    /// Full forward. `map`: an encoding of exactly this input's polygon set computed earlier, or
    /// `None` to compute it now.
    pub fn forward(&self, inputs: &SceneInputs, map: Option<&MapEncoding>) -> Result<ModelOutput> {
        let map = match map {
            Some(m) => m.clone(),
            None => self.encode_map(inputs)?,
        };
        let (t0, f0) = (std::time::Instant::now(), matmul_flops());
        let enc = self
            .agent_encoder
            .forward(inputs, &map, &self.device, self.mode)?;
        let (t1, f1) = (std::time::Instant::now(), matmul_flops());
        let dec = self
            .decoder
            .forward(inputs, &map, &enc.x_a, &self.device, self.mode)?;
        let stage_times = StageTimes {
            agent_encoder: t1 - t0,
            decoder: t1.elapsed(),
            agent_encoder_flops: f1.saturating_sub(f0),
            decoder_flops: matmul_flops().saturating_sub(f1),
        };
        let caip_mean_weight = match (enc.caip_mean_weight, dec.caip_mean_weight) {
            (Some(a), Some(b)) => Some(((a + b)? * 0.5)?),
            (a, b) => a.or(b),
        };
        Ok(ModelOutput {
            targets: inputs.targets.clone(),
            loc_propose_pos: dec.loc_propose_pos,
            scale_propose_pos: dec.scale_propose_pos,
            loc_refine_pos: dec.loc_refine_pos,
            scale_refine_pos: dec.scale_refine_pos,
            pi: dec.pi,
            heading: dec.heading,
            caip: CaipStats {
                pl2a: enc.caip,
                pl2m: dec.caip,
            },
            caip_mean_weight,
            map,
            x_a: enc.x_a,
            stage_times,
        })
    }
}

fn wrap(a: f64) -> f64 {
    use std::f64::consts::PI;
    (a + PI).rem_euclid(2.0 * PI) - PI
}

impl ModelOutput {
    /// Global-frame forecasts of the target agents (refined trajectories), in the order of
    /// `inputs.targets`, modes in the model's order. Headings come from the heading head when the
    /// model has one, otherwise from the direction of travel between consecutive predicted
    /// positions; scales are the Laplace scales of the refined positions.
    pub fn forecasts(&self, inputs: &SceneInputs) -> Result<Vec<Forecast>> {
        let f = &inputs.features;
        if self.targets != inputs.targets {
            candle_core::bail!(
                "forecasts: outputs were computed for other targets than these inputs"
            );
        }
        let (t, k, steps, _) = self.loc_refine_pos.dims4()?;
        let loc = self.loc_refine_pos.flatten_all()?.to_vec1::<f32>()?;
        let scale = self.scale_refine_pos.flatten_all()?.to_vec1::<f32>()?;
        let prob = candle_nn::ops::softmax(&self.pi, 1)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let head = match &self.heading {
            Some(h) => Some(h.loc_refine_head.flatten_all()?.to_vec1::<f32>()?),
            None => None,
        };
        let mut out = Vec::with_capacity(t);
        for (row, &agent) in self.targets.iter().enumerate() {
            let cur = agent as usize * STEPS + CURRENT_STEP;
            let (Some(p0), Some(&psi)) = (f.agent_position.get(cur), f.agent_heading.get(cur))
            else {
                candle_core::bail!("forecasts: agent {agent} has no current state in the features");
            };
            let (c, s) = (psi.cos(), psi.sin());
            let origin = [p0[0] + f.origin[0], p0[1] + f.origin[1]];
            let mut modes = Vec::with_capacity(k);
            for mode in 0..k {
                let base = (row * k + mode) * steps;
                let mut pos = Vec::with_capacity(steps);
                let mut hd = Vec::with_capacity(steps);
                let mut sc = Vec::with_capacity(steps);
                let (mut prev, mut prev_heading) = ([0.0f64, 0.0], 0.0f64);
                for step in 0..steps {
                    let i = base + step;
                    let (x, y) = (loc[2 * i] as f64, loc[2 * i + 1] as f64);
                    pos.push([origin[0] + c * x - s * y, origin[1] + s * x + c * y]);
                    sc.push([f64::from(scale[2 * i]), f64::from(scale[2 * i + 1])]);
                    let local = match &head {
                        Some(h) => h[i] as f64,
                        None => {
                            // Direction of travel; a standing agent keeps its last heading.
                            let (dx, dy) = (x - prev[0], y - prev[1]);
                            if dx.hypot(dy) > 1e-3 {
                                prev_heading = dy.atan2(dx);
                            }
                            prev_heading
                        }
                    };
                    prev = [x, y];
                    hd.push(wrap(local + psi));
                }
                modes.push(ForecastMode {
                    probability: f64::from(prob[row * k + mode]),
                    positions: pos,
                    headings: Some(hd),
                    scales: Some(sc),
                });
            }
            out.push(Forecast {
                agent_id: f.agent_ids.get(agent as usize).cloned().unwrap_or_default(),
                modes,
            });
        }
        Ok(out)
    }

    /// The forecasts of a [`Batch`]'s forward, split per scene (in batch order, each scene's in
    /// the order of its targets): each scene's origin added back (global frame), modes most
    /// probable first (a stable sort: equally probable modes keep the model's order). The one way
    /// from a forward to forecasts for serving and evaluation alike.
    pub fn per_scene(&self, batch: &Batch) -> Result<Vec<Vec<Forecast>>> {
        let mut out: Vec<Vec<Forecast>> = batch.scenes.iter().map(|_| Vec::new()).collect();
        for (mut f, &agent) in self
            .forecasts(&batch.inputs)?
            .into_iter()
            .zip(&self.targets)
        {
            let agent = agent as usize;
            let Some(i) = batch.scenes.iter().position(|s| s.agents.contains(&agent)) else {
                candle_core::bail!("forecasts: agent {agent} lies in no scene of the batch");
            };
            let span = &batch.scenes[i];
            for p in f.modes.iter_mut().flat_map(|m| &mut m.positions) {
                *p = [p[0] + span.origin[0], p[1] + span.origin[1]];
            }
            // Stable: equal probabilities keep mode order.
            f.modes
                .sort_by(|a, b| b.probability.total_cmp(&a.probability));
            out[i].push(f);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::super::weights;
    use super::*;
    use candle_nn::VarMap;

    fn counts(cfg: &Config) -> (usize, usize, usize, usize) {
        let vm = VarMap::new();
        weights::init(cfg, &vm, &Device::Cpu, 0).unwrap();
        (
            weights::count_parameters(&vm, ""),
            weights::count_parameters(&vm, "encoder.map_encoder."),
            weights::count_parameters(&vm, "encoder.agent_encoder."),
            weights::count_parameters(&vm, "decoder."),
        )
    }

    #[test]
    fn qcnet_preset_has_the_reference_parameter_count() {
        assert_eq!(
            counts(&Config::qcnet()),
            (7_660_673, 868_160, 2_224_768, 4_567_745)
        );
        let with_head = Config {
            output_head: true,
            ..Config::qcnet()
        };
        assert_eq!(counts(&with_head).0, 7_781_857);
    }

    #[test]
    fn paper_and_small_preset_counts() {
        let (paper, ..) = counts(&Config::paper());
        let (small, ..) = counts(&Config::small());
        println!("parameters: paper {paper}, small {small}");
        assert!(paper > 7_781_857 && small < paper / 3);
    }
}
